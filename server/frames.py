"""The robots' live camera frames: the latest JPEG of each camera, in memory only.

The console shows the wrist cameras at a few frames per second while an episode runs; the
episode's own recording keeps the video. So a frame lives until the next one replaces it
and is never written to the database or the disk. Each server process keeps its own:
with several behind a load balancer, a console sees the frames of the process its robot
sends to (the robot and its console go through the same one in the lab's setup).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from datetime import datetime

from server.models import utcnow

CAMERA = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
MAX_CAMERAS = 16  # per robot: a robot naming more is refused, not let grow the memory


@dataclass(frozen=True)
class Frame:
    jpeg: bytes
    seq: int  # counts this camera's frames since the server started
    at: datetime


class TooManyCameras(ValueError):
    pass


def is_jpeg(data: bytes) -> bool:
    """A whole JPEG: its start-of-image and end-of-image markers (a frame cut short on the
    way has no end marker)."""
    return len(data) >= 4 and data[:3] == b"\xff\xd8\xff" and data[-2:] == b"\xff\xd9"


class FrameStore:
    def __init__(self, max_cameras: int = MAX_CAMERAS) -> None:
        self._frames: dict[str, dict[str, Frame]] = {}
        self._lock = threading.Lock()
        self.max_cameras = max_cameras

    def put(self, robot_id: str, camera: str, jpeg: bytes) -> Frame:
        with self._lock:
            cameras = self._frames.setdefault(robot_id, {})
            last = cameras.get(camera)
            if last is None and len(cameras) >= self.max_cameras:
                raise TooManyCameras(f"robot {robot_id} already sends {len(cameras)} cameras, "
                                     f"the most one may")
            frame = Frame(jpeg, 1 if last is None else last.seq + 1, utcnow())
            cameras[camera] = frame
            return frame

    def get(self, robot_id: str, camera: str) -> Frame | None:
        with self._lock:
            return self._frames.get(robot_id, {}).get(camera)

    def cameras(self, robot_id: str) -> dict[str, Frame]:
        with self._lock:
            return dict(self._frames.get(robot_id, {}))
