"""The hold between episodes: a continuous plant's motors go limp 25 ms after their last
command, so while nothing runs an episode a control core holds the robot still (IDLE: the
follower keeps its pose, the leader floats), and a robot stopped (SAFE) stays stopped until
a person resets it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from control.core.controller import ControlCore
from control.core.loop import FixedRateLoop
from control.core.modes import Event, Mode
from control.session.config import RobotInSafe
from control.session.plant import Plant

_T = TypeVar("_T")


class RobotHold:
    def __init__(self, plant: Plant, loop: FixedRateLoop,
                 make_core: Callable[[], ControlCore]) -> None:
        """``make_core``: a new core on the plant's devices, with no policy."""
        self.plant, self.loop, self._make_core = plant, loop, make_core
        # Every cycle of the hold (the server's status report), when set.
        self.on_status: Callable[[ControlCore], None] | None = None
        self._core: ControlCore | None = None
        self._powered = False  # the plant's devices started (the first cycle ran)
        self._stopped_by: str | None = None  # why the last episode ended in SAFE, if it did

    @property
    def needed(self) -> bool:
        """The plant's motors are live and need commands all the time."""
        return self.plant.continuous and self._powered

    @property
    def in_safe(self) -> bool:
        """The robot was stopped (e-stop, fault) while held between episodes."""
        return self._core is not None and self._core.mode is Mode.SAFE

    def power(self) -> None:
        if not self._powered:
            self.plant.start()
            self._powered = True

    def check_not_safe(self) -> None:
        if self.in_safe:
            assert self._core is not None
            raise RobotInSafe(f"the robot is in SAFE ({safe_reason(self._core)}); "
                              "reset it first")

    def after_episode(self, core: ControlCore) -> None:
        """The episode's core is done: a robot it left stopped stays stopped, and on a
        continuous plant the hold starts from the episode's last command (a gripper closed
        on an object keeps squeezing it; held where it reads, it would let go)."""
        self._stopped_by = safe_reason(core) if core.mode is Mode.SAFE else None
        if self.plant.continuous:
            self._core = self._new(self._stopped_by, core.last_target)

    def drop(self) -> None:
        """The next hold gets a new core; whether the robot is stopped carries over to it
        (a reset the person made at the held robot, too)."""
        core = self._core
        if core is not None:
            self._stopped_by = safe_reason(core) if core.mode is Mode.SAFE else None
        self._core = None

    def until(self, done: Callable[[], bool]) -> None:
        """Hold the robot still until ``done()``."""
        self.power()
        if self._core is None:
            self._core = self._new(self._stopped_by, None)
        core, report = self._core, self.on_status

        def cycle(_: int) -> bool:
            core.cycle(self.plant.now())
            if report is not None:
                report(core)
            self.plant.advance()
            return not done()

        self.loop.run(cycle)

    def during(self, work: Callable[[], _T]) -> _T:
        """``work()``, on a thread of its own with the robot held meanwhile, where the
        plant needs that; else simply ``work()``."""
        if not self.needed:
            return work()
        result: list[_T] = []
        error: list[BaseException] = []

        def run() -> None:
            try:
                result.append(work())
            except BaseException as exc:  # re-raised on the session's thread
                error.append(exc)

        worker = threading.Thread(target=run, name="between-episodes", daemon=True)
        worker.start()
        self.until(lambda: not worker.is_alive())
        worker.join()
        if error:
            raise error[0]
        return result[0]

    def _new(self, stopped_by: str | None, target: np.ndarray | None) -> ControlCore:
        """A core that holds the robot: at ``target`` (else where it reads), in SAFE when
        ``stopped_by`` says why it was stopped."""
        core = self._make_core()
        core.accepts_start = False  # only an episode starts the robot
        if target is not None:
            core.hold_at(target)
        if stopped_by is not None:
            # SAFE (damping only) must not turn into a stiff hold by a new core taking
            # over: the hold starts in SAFE, and a reset is needed as after an e-stop.
            core.modes.handle(Event.ESTOP)
            core.alert(self.plant.now(), "safe", stopped_by)
        return core


def safe_reason(core: ControlCore) -> str:
    """Why a core is in SAFE: its last safe alert (an e-stop, a fault)."""
    return next((a.message for a in reversed(core.alerts) if a.kind == "safe"), "stopped")
