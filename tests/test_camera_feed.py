"""The live camera feed: frames offered by the control loop when one is due, encoded and
sent by a thread of its own, the newest winning, a failing send dropping a frame and no
more."""

from __future__ import annotations

import io
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from control.link.frames import FrameFeed, encode_jpeg


@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 64), w=st.integers(1, 64), value=st.integers(0, 255))
def test_a_frame_is_a_jpeg_of_its_size_and_colour(h: int, w: int, value: int) -> None:
    data = encode_jpeg(np.full((h, w, 3), value, np.uint8), quality=90)
    image = Image.open(io.BytesIO(data))
    assert (image.format, image.size) == ("JPEG", (w, h))
    assert np.abs(np.asarray(image).astype(int) - value).max() <= 8  # lossy, not wrong


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 4), np.uint8),
                                 np.zeros((4, 4, 3), np.float32)])
def test_what_is_not_an_rgb_frame_is_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="RGB uint8"):
        encode_jpeg(bad)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_frames_are_due_at_the_period_and_the_newest_is_sent() -> None:
    clock, sent = Clock(), []
    gate, entered, arrived = threading.Event(), threading.Event(), threading.Semaphore(0)

    def send(camera: str, jpeg: bytes) -> None:
        entered.set()
        gate.wait(10)  # held: the loop offers more meanwhile
        sent.append((camera, np.asarray(Image.open(io.BytesIO(jpeg)))[0, 0, 0]))
        arrived.release()

    feed = FrameFeed(send, period=0.5, clock=clock)
    feed.start()
    try:
        assert feed.wants()
        feed.offer({"left": np.full((8, 8, 3), 10, np.uint8)})
        assert not feed.wants()  # the loop renders nothing until the next is due
        clock.now = 0.49
        assert not feed.wants()
        clock.now = 0.5
        assert feed.wants()
        # While the first is on its way, two more come: the older of them is dropped.
        assert entered.wait(10)
        for value in (100, 200):
            feed.offer({"left": np.full((8, 8, 3), value, np.uint8)})
        gate.set()
        assert arrived.acquire(timeout=10) and arrived.acquire(timeout=10)
        assert [c for c, _ in sent] == ["left", "left"]
        assert abs(int(sent[0][1]) - 10) <= 8 and abs(int(sent[1][1]) - 200) <= 8
        assert feed.dropped == 1 and feed.sent == 2
    finally:
        feed.close()


def test_a_send_that_fails_drops_its_frame_and_the_next_goes() -> None:
    calls: list[str] = []
    failed, done = threading.Event(), threading.Event()

    def send(camera: str, jpeg: bytes) -> None:
        calls.append(camera)
        if len(calls) == 1:
            failed.set()
            raise ConnectionError("server away")
        done.set()

    clock = Clock()
    feed = FrameFeed(send, period=0.1, clock=clock)
    feed.start()
    try:
        feed.offer({"left": np.zeros((4, 4, 3), np.uint8)})
        assert failed.wait(10)
        clock.now = 1.0
        feed.offer({"left": np.zeros((4, 4, 3), np.uint8)})
        assert done.wait(10)
        assert feed.dropped == 1 and feed.sent == 1
        assert "server away" in feed.last_error
    finally:
        feed.close()
    assert feed._thread is not None and not feed._thread.is_alive()


def test_the_simulation_renders_a_step_once_for_everyone_who_asks() -> None:
    """The recorder, the 3D view and the live feed ask at the same step: one render. A new
    step, or a reset to time 0 with the scene moved, renders again."""
    from control.session import ControlSession, SimRunConfig

    session = ControlSession(SimRunConfig(task="pick", image_size=(24, 32),
                                          episode_seconds=0.2))
    try:
        plant = session.plant
        first = plant.frames()
        assert plant.frames() is first and plant.preview((8, 8)) is first  # recorded size
        session.run()
        after = plant.frames()
        assert after is not first
        session.env.reset(seed=7)
        at_start = plant.frames()
        assert at_start is not after
        session.env.reset(seed=8)  # time 0 again, the objects elsewhere
        assert plant.frames() is not at_start
    finally:
        session.close()


def test_a_machine_that_cannot_render_says_why_and_the_feed_stops(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """No offscreen GL (no libEGL, say): PyOpenGL raises errors of its own, which read as
    "cannot render offscreen", so `up` records no cameras and the live feed stops, rather
    than the control process dying on them."""
    import mujoco

    from control.session import ControlSession, SimRunConfig, viewing
    from control.sim import backend

    class NullFunctionError(Exception):  # what PyOpenGL raises without the library
        pass

    def no_gl(*args: object, **kwargs: object) -> None:
        raise NullFunctionError("OSMesaCreateContextExt: the library was not found")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    problem = backend.offscreen_rendering_problem()
    assert problem is not None and "cannot render offscreen" in problem
    assert "library was not found" in problem
    session = ControlSession(SimRunConfig(task="pick", episode_seconds=0.1))
    try:
        with pytest.raises(backend.RendererUnavailableError, match="cannot render offscreen"):
            session.plant.preview((8, 8))
        feed = FrameFeed(lambda camera, jpeg: None)
        obs = session.env.observe()
        core = session._core(None)
        assert viewing.show(None, feed, session.plant, core, obs, None) is None
    finally:
        session.close()
