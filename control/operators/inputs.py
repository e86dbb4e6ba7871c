"""Operator inputs: one abstraction for the handle and everything that stands in for it.

The Quest controller on the leader (trigger = gripper, buttons = take over / release, save,
discard, reset), the terminal keyboard, commands from the server, Viser GUI buttons and the
simulated operator all push `HandleEvent`s (discrete presses) and `HandleAxes` (continuous
trigger and joystick values) into one `InputBus`. The control loop drains it once a cycle,
so inputs never block the loop and every source is handled the same way.
"""

from __future__ import annotations

import enum
import queue
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


class Button(enum.Enum):
    TAKE_OVER = "take_over"
    RELEASE = "release"
    SAVE = "save"  # end the episode and keep it
    DISCARD = "discard"  # end the episode and drop it
    RESET = "reset"  # reset the scene / leave SAFE
    ESTOP = "estop"
    START = "start"  # start an episode (teleop, or policy when one is deployed)
    STOP = "stop"
    # In a take-over: the recovery is over, the person now carries on with the task
    # (contract.episode.Segment)
    MARK_CORRECTION = "mark_correction"


@dataclass(frozen=True)
class HandleEvent:
    button: Button
    source: str  # "handle" | "keyboard" | "server" | "viser" | "simulated"
    operator: str = ""  # who pressed it (authenticated operator name for server commands)


@dataclass
class HandleAxes:
    """Continuous handle state; the latest value wins."""

    gripper: np.ndarray = field(default_factory=lambda: np.zeros(2))  # 0 open … 1 closed
    base: np.ndarray = field(default_factory=lambda: np.zeros(3))  # forward, lateral, yaw
    torso: float | None = None  # gantry target (m); None: hold


class InputBus:
    """Thread-safe: producers on any thread, one consumer (the control loop)."""

    def __init__(self) -> None:
        self._events: queue.SimpleQueue[HandleEvent] = queue.SimpleQueue()
        self._axes = HandleAxes()
        self._lock = threading.Lock()

    def press(self, button: Button, source: str, operator: str = "") -> None:
        self._events.put(HandleEvent(button, source, operator))

    def set_axes(self, gripper: np.ndarray | None = None, base: np.ndarray | None = None,
                 torso: float | None = None) -> None:
        with self._lock:
            if gripper is not None:
                self._axes.gripper = np.clip(np.asarray(gripper, float), 0.0, 1.0)
            if base is not None:
                self._axes.base = np.asarray(base, float)
            if torso is not None:
                self._axes.torso = float(torso)

    def reset_axes(self) -> None:
        """Trigger released, joystick centred (a new episode starts from rest)."""
        with self._lock:
            self._axes = HandleAxes()

    def drain(self) -> list[HandleEvent]:
        events = []
        while True:
            try:
                events.append(self._events.get_nowait())
            except queue.Empty:
                return events

    def axes(self) -> HandleAxes:
        with self._lock:
            a = self._axes
            return HandleAxes(a.gripper.copy(), a.base.copy(), a.torso)


KEYMAP = {
    "t": Button.TAKE_OVER, "r": Button.RELEASE, "s": Button.SAVE, "d": Button.DISCARD,
    "x": Button.RESET, " ": Button.ESTOP, "g": Button.START, "q": Button.STOP,
    "c": Button.MARK_CORRECTION,
}


def keyboard_thread(bus: InputBus, read_char: Callable[[], str] | None = None
                    ) -> threading.Thread:
    """Terminal keys as handle buttons (one key per line unless the terminal is raw):
    t take over · r release · s save · d discard · x reset · space e-stop · g start · q stop ·
    c recovery over (correcting)."""

    def read() -> str:
        return sys.stdin.read(1)

    reader = read_char or read

    def run() -> None:
        while True:
            ch = reader()
            if ch == "":
                return  # end of input
            button = KEYMAP.get(ch.lower())
            if button is not None:
                bus.press(button, "keyboard")

    thread = threading.Thread(target=run, name="keyboard-input", daemon=True)
    thread.start()
    return thread
