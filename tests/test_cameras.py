"""Cameras: capture threads, capture stamps, matching frames to control steps."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from control.hardware.cameras import (
    CameraError,
    CameraSet,
    ThreadedCamera,
    open_camera,
    open_cameras,
    synthetic,
)
from control.hardware.config import CameraConfig


def frame_index(image: np.ndarray) -> int:
    return int.from_bytes(bytes(image[0, :4, 0]), "big")


def wait_for(predicate, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def test_a_step_gets_the_newest_frame_captured_before_it_never_a_later_one():
    camera = synthetic("wrist", (48, 64), fps=100.0)
    cameras = CameraSet([camera])
    cameras.start()
    try:
        wait_for(lambda: camera.captured >= 5)
        t = time.monotonic()
        wait_for(lambda: camera.captured >= 8)  # frames after t exist now
        frame = camera.at(t)
        assert frame is not None and frame.stamp <= t
        later = [f for f in list(camera._frames) if f.stamp > t]
        assert later and all(f.index > frame.index for f in later)
        image = cameras.frames_at(t)["wrist"]
        assert image.shape == (48, 64, 3) and image.dtype == np.uint8
        assert frame_index(image) == frame.index
        # A newer step gets a newer frame: the stream moves on.
        assert frame_index(cameras.frames_at(time.monotonic())["wrist"]) > frame.index
    finally:
        cameras.close()


def test_before_the_first_frame_a_step_gets_black_of_the_right_shape():
    camera = synthetic("wrist", (24, 32), fps=30.0)
    cameras = CameraSet([camera])  # not started: nothing captured
    frames = cameras.frames_at(time.monotonic())
    assert frames["wrist"].shape == (24, 32, 3) and not frames["wrist"].any()


def test_a_stalled_camera_is_counted_and_a_failed_one_is_an_error():
    calls = {"n": 0}

    def grab() -> np.ndarray:
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError("device unplugged")
        return np.zeros((8, 8, 3), np.uint8)

    camera = ThreadedCamera("flaky", (8, 8), grab)
    cameras = CameraSet([camera], max_age=0.05)
    cameras.start()
    try:
        wait_for(lambda: camera.error is not None)
        with pytest.raises(CameraError, match="flaky: device unplugged"):
            cameras.frames_at(time.monotonic())
    finally:
        cameras.close()

    release = threading.Event()
    frames = iter([np.zeros((8, 8, 3), np.uint8)])

    def one_then_stall() -> np.ndarray:
        image = next(frames, None)
        if image is None:
            release.wait()
            raise OSError("closed")
        return image

    still = ThreadedCamera("still", (8, 8), one_then_stall)
    cameras = CameraSet([still], max_age=0.05)
    cameras.start()
    try:
        wait_for(lambda: still.captured == 1)
        cameras.frames_at(time.monotonic() + 1.0)  # a step a second after the last frame
        assert cameras.stale == 1
    finally:
        release.set()
        cameras.close()


def test_a_frame_of_the_wrong_size_stops_the_camera_with_a_clear_error():
    camera = ThreadedCamera("wrist", (480, 640), lambda: np.zeros((240, 320, 3), np.uint8))
    camera.start()
    wait_for(lambda: camera.error is not None)
    assert "320x240, configured 640x480" in camera.error
    camera.close()


def test_vendor_cameras_without_their_library_name_the_extra_to_install():
    for config in (CameraConfig("left_wrist", "realsense", (480, 640), 30.0, serial="1"),
                   CameraConfig("usb", "uvc", (480, 640), 30.0, device="0")):
        try:
            camera = open_camera(config)
        except CameraError as exc:
            assert "robocopilot[cameras]" in str(exc) or "cannot open" in str(exc)
        else:  # the library and a device are present: it opens
            camera.close()


def test_open_cameras_from_config_delivers_both_wrists_at_30_fps():
    configs = [CameraConfig(n, "synthetic", (480, 640), 30.0) for n in ("left", "right")]
    cameras = open_cameras(configs)
    cameras.start()
    try:
        start = time.monotonic()
        wait_for(lambda: all(c.captured >= 10 for c in cameras.cameras.values()))
        elapsed = time.monotonic() - start
        assert elapsed > 9 / 30.0 * 0.8  # paced at the configured rate, not flat out
        assert set(cameras.frames_at(time.monotonic())) == {"left", "right"}
    finally:
        cameras.close()
