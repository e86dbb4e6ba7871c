"""The wrist cameras, live to the console: a few frames a second, as JPEGs, to the server
(server.frames keeps the latest of each camera in memory).

The control loop offers frames when ``wants`` says one is due and never waits: the latest
offer waits in a one-frame slot, and a thread of its own encodes and sends it. A frame that
cannot be sent (the server away, a slow network) is dropped, not queued: a live view wants
the newest frame, and the episode's recording keeps them all.
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Callable

import numpy as np

PREVIEW_SIZE = (120, 160)  # (height, width) rendered for the console when none is recorded


def encode_jpeg(image: np.ndarray, quality: int = 75) -> bytes:
    """An RGB uint8 image (height, width, 3) as a JPEG."""
    from PIL import Image

    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"a frame is RGB uint8 (height, width, 3), not {image.dtype} "
                         f"{image.shape}")
    out = io.BytesIO()
    Image.fromarray(image).save(out, format="JPEG", quality=quality)
    return out.getvalue()


class FrameFeed:
    def __init__(self, send: Callable[[str, bytes], None], period: float = 1 / 3,
                 quality: int = 75, clock: Callable[[], float] = time.monotonic) -> None:
        """``send(camera, jpeg)``: one frame to the server (raises when it cannot)."""
        self.send, self.period, self.quality, self.clock = send, period, quality, clock
        self._slot: dict[str, np.ndarray] | None = None
        self._offered_at = -float("inf")
        self._ready = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.dropped = 0
        self.last_error = ""

    def wants(self) -> bool:
        """A frame is due (the loop renders one only then)."""
        return self.clock() - self._offered_at >= self.period

    def offer(self, frames: dict[str, np.ndarray]) -> None:
        """The newest frames, one per camera; replaces any the thread has not taken yet."""
        self._offered_at = self.clock()
        if not frames:
            return
        with self._ready:
            if self._slot is not None:
                self.dropped += 1
            self._slot = {name: np.array(image, copy=True) for name, image in frames.items()}
            self._ready.notify()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="camera-feed", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._ready:
            self._stop = True
            self._ready.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            with self._ready:
                while self._slot is None and not self._stop:
                    self._ready.wait()
                if self._stop:
                    return
                frames, self._slot = self._slot, None
            assert frames is not None
            for name, image in frames.items():
                try:
                    self.send(name, encode_jpeg(image, self.quality))
                    self.sent += 1
                except Exception as exc:  # lossy by design: the next frame tries again
                    self.dropped += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
