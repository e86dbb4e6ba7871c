"""Cameras of the robot: RealSense (pyrealsense2), UVC (OpenCV) and a synthetic one for tests.

Each camera captures on its own thread and stamps every frame with the host's monotonic
clock at capture, the clock the motor readings are stamped with; a control step takes, per
camera, the newest frame captured at or before the step (never one from its future), and
knows how old it is. The vendor libraries are optional extras (``robocopilot[cameras]``),
imported only when such a camera is opened.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from control.hardware.config import CameraConfig

HISTORY = 8  # frames kept per camera for matching (a quarter of a second at 30 fps)


class CameraError(RuntimeError):
    """A camera could not be opened or stopped delivering frames."""


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # (height, width, 3) uint8 RGB
    stamp: float  # time.monotonic() at capture
    index: int  # frames captured by this camera before this one


class ThreadedCamera:
    """Captures with ``grab`` (blocking until the next frame) on a thread of its own."""

    def __init__(self, name: str, size: tuple[int, int], grab: Callable[[], np.ndarray],
                 close: Callable[[], None] = lambda: None) -> None:
        self.name = name
        self.size = size
        self._grab = grab
        self._release = close
        self._frames: deque[Frame] = deque(maxlen=HISTORY)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self.error: str | None = None  # why capture stopped, if it did
        self.captured = 0

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                image = self._grab()
            except Exception as exc:  # a camera unplugged mid-run: say so, do not crash
                self.error = f"camera {self.name}: {exc}"
                return
            stamp = time.monotonic()
            if image.shape[:2] != self.size:
                self.error = (f"camera {self.name}: frame is {image.shape[1]}x{image.shape[0]}, "
                              f"configured {self.size[1]}x{self.size[0]}")
                return
            with self._lock:
                self._frames.append(Frame(image, stamp, self.captured))
                self.captured += 1

    def at(self, t: float) -> Frame | None:
        """The newest frame captured at or before ``t`` (monotonic), if any is kept."""
        with self._lock:
            for frame in reversed(self._frames):
                if frame.stamp <= t:
                    return frame
        return None

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._release()


class CameraSet:
    """The robot's cameras, matched to control steps."""

    def __init__(self, cameras: Sequence[ThreadedCamera], max_age: float = 0.2) -> None:
        self.cameras = {c.name: c for c in cameras}
        self.max_age = max_age  # s: an older match means the camera has stalled
        self.stale = 0  # steps that had to reuse a frame older than max_age

    def start(self) -> None:
        for camera in self.cameras.values():
            camera.start()

    def sizes(self) -> dict[str, tuple[int, int]]:
        return {name: c.size for name, c in self.cameras.items()}

    def frames_at(self, t: float) -> dict[str, np.ndarray]:
        """One frame per camera for the step at ``t``: black until a camera's first frame
        (the recording keeps its shape), and a CameraError once one has failed."""
        out = {}
        for name, camera in self.cameras.items():
            if camera.error is not None:
                raise CameraError(camera.error)
            frame = camera.at(t)
            if frame is None:
                out[name] = np.zeros((*camera.size, 3), np.uint8)
                continue
            if t - frame.stamp > self.max_age:
                self.stale += 1
            out[name] = frame.image
        return out

    def close(self) -> None:
        for camera in self.cameras.values():
            camera.close()


def synthetic(name: str, size: tuple[int, int], fps: float) -> ThreadedCamera:
    """A test pattern at ``fps``: a bar that moves one column per frame over a gradient,
    and the frame index in the first pixel row, so tests can tell frames apart."""
    h, w = size
    base = np.zeros((h, w, 3), np.uint8)
    base[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    base[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    count = [0]
    due = [time.monotonic()]

    def grab() -> np.ndarray:
        delay = due[0] - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        due[0] = max(due[0] + 1.0 / fps, time.monotonic())
        n = count[0]
        count[0] += 1
        image = base.copy()
        image[:, n % w, 2] = 255
        image[0, :4, :] = np.frombuffer(n.to_bytes(4, "big"), np.uint8)[:, None]
        return image

    return ThreadedCamera(name, size, grab)


def uvc(name: str, device: str, size: tuple[int, int], fps: float) -> ThreadedCamera:
    cv2 = _optional("cv2", "opencv-python-headless", "a UVC camera")
    capture = cv2.VideoCapture(int(device) if device.isdigit() else device)
    if not capture.isOpened():
        raise CameraError(f"camera {name}: cannot open UVC device {device}")
    h, w = size
    capture.set(cv2.CAP_PROP_FRAME_WIDTH, w)
    capture.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
    capture.set(cv2.CAP_PROP_FPS, fps)

    def grab() -> np.ndarray:
        ok, image = capture.read()
        if not ok:
            raise CameraError("no frame from the UVC device (unplugged?)")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    return ThreadedCamera(name, size, grab, capture.release)


def realsense(name: str, serial: str, size: tuple[int, int], fps: float) -> ThreadedCamera:
    rs = _optional("pyrealsense2", "pyrealsense2", "a RealSense camera")
    pipeline = rs.pipeline()
    config = rs.config()
    config.enable_device(serial)
    h, w = size
    config.enable_stream(rs.stream.color, w, h, rs.format.rgb8, int(fps))
    try:
        pipeline.start(config)
    except RuntimeError as exc:
        raise CameraError(f"camera {name}: RealSense {serial}: {exc}") from exc

    def grab() -> np.ndarray:
        frames = pipeline.wait_for_frames(timeout_ms=1000)
        return np.asanyarray(frames.get_color_frame().get_data()).copy()

    return ThreadedCamera(name, size, grab, pipeline.stop)


def open_camera(config: CameraConfig) -> ThreadedCamera:
    if config.kind == "synthetic":
        return synthetic(config.name, config.size, config.fps)
    if config.kind == "uvc":
        assert config.device is not None  # the config's validation requires it
        return uvc(config.name, config.device, config.size, config.fps)
    assert config.serial is not None
    return realsense(config.name, config.serial, config.size, config.fps)


def open_cameras(configs: Sequence[CameraConfig]) -> CameraSet:
    opened: list[ThreadedCamera] = []
    try:
        for c in configs:
            opened.append(open_camera(c))
    except BaseException:
        for camera in opened:
            camera.close()
        raise
    return CameraSet(opened)


def _optional(module: str, package: str, what: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise CameraError(f"{what} needs the {package} package: pip install "
                          f"'robocopilot[cameras]'") from None
