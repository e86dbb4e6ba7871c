"""One episode's life on a plant, from START to SAVE or DISCARD: the control core drives at
the joint rate; at the policy rate the operator (simulated or the view's mouse) observes,
the view and the console are told, and the episode ends when the task is done or its time
is up; every recorded step goes to the sink."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from control.core.controller import ControlCore
from control.core.loop import FixedRateLoop
from control.core.modes import Event, Mode, Source
from control.core.policy_rate import StepRecord
from control.operators.inputs import Button, InputBus
from control.operators.mouse import MouseOperator
from control.operators.simulated import SimulatedOperator
from control.session.config import HELP_WINDOW, EpisodeSink, OperatorKind
from control.session.plant import Plant
from control.tasks.base import Observation
from control.tasks.evaluation import EpisodeResult

# The buttons that end an episode: RESET resets the scene (the episode so far is dropped);
# one that left SAFE is not among the core's buttons.
_ENDS = (Button.SAVE, Button.DISCARD, Button.RESET)


@dataclass
class EpisodeParts:
    core: ControlCore
    operator: SimulatedOperator | None
    sink: EpisodeSink | None


class EpisodeRun:
    def __init__(self, plant: Plant, bus: InputBus, parts: EpisodeParts, *, seed: int,
                 subtasks: int, limit: float, operator_kind: OperatorKind,
                 mouse: MouseOperator | None = None,
                 on_observation: Callable[[ControlCore, Observation], None] | None = None
                 ) -> None:
        """``limit``: s of episode time; ``on_observation``: the view and the console's
        reports, at the policy rate."""
        self.plant, self.bus, self.parts = plant, bus, parts
        self.seed, self.limit, self.operator_kind = seed, limit, operator_kind
        self.mouse = mouse
        self._report = on_observation
        self.progress = tuple(False for _ in range(subtasks))
        self.end = ""  # the button that ended the episode
        self.steps = self.human_steps = 0

    def run(self, loop: FixedRateLoop, joint_period: float, power: Callable[[], None]
            ) -> float:
        """Drive the episode to its end; its wall time. ``power``: starts the plant's
        devices at the first cycle."""
        core, plant = self.parts.core, self.plant
        if self.mouse is not None:
            self.mouse.let_go(press=False)  # a new episode starts with hands off
        core.policy_rate.on_observation = self._observe
        core.policy_rate.on_step = self._step
        self.bus.drain()
        self.bus.reset_axes()
        plant.before_start()
        self.bus.press(Button.START, self._presser)
        power()
        start = time.perf_counter()
        loop.run(self._cycle, max_cycles=int((self.limit + 5.0) / joint_period))
        wall = time.perf_counter() - start
        if core.mode is not Mode.IDLE and core.mode is not Mode.SAFE:
            core.modes.handle(Event.STOP)
        return wall

    @property
    def discarded(self) -> bool:
        return self.end in (Button.DISCARD.value, Button.RESET.value)

    def result(self, wall: float) -> EpisodeResult:
        """How it went, as it stands at its end (before the recording is finished: the
        hold meanwhile moves a continuous plant's clock on)."""
        core, operator = self.parts.core, self.parts.operator
        progress = self.plant.progress()
        takeovers = [t for t, tr in core.transitions
                     if tr.accepted and tr.before is Mode.POLICY and tr.after is Mode.TELEOP]
        after_help = sum(any(0.0 <= t - h <= HELP_WINDOW for h in core.policy_watch.help_requests)
                         for t in takeovers)
        return EpisodeResult(
            seed=self.seed, success=bool(all(progress)), subtasks=progress, steps=self.steps,
            sim_time=self.plant.now(), wall_time=wall, human_steps=self.human_steps,
            interventions=len(takeovers),
            alerts=tuple(f"{a.kind}: {a.message}" for a in core.alerts),
            help_requests=len(core.policy_watch.help_requests), interventions_after_help=after_help,
            gave_up=operator is not None and operator.gave_up)

    @property
    def _presser(self) -> str:
        return "simulated" if self.parts.operator is not None else "auto"

    def _observe(self, obs: Observation, proposal: np.ndarray | None) -> None:
        core, operator, plant, mouse = (self.parts.core, self.parts.operator, self.plant,
                                        self.mouse)
        with plant.world():
            if operator is not None:
                operator.observe(obs, proposal, core.mode, self.progress,
                                 core.policy_watch.help_requested)
            if mouse is not None:
                mouse.observe(obs, core.mode)
        if self._report is not None:
            self._report(core, obs)
        self.progress = plant.progress()
        if self.end:
            return
        finished = all(self.progress) or obs.time >= self.limit
        if finished and self.operator_kind != "keyboard":
            self.bus.press(Button.SAVE, self._presser)

    def _step(self, record: StepRecord) -> None:
        self.steps += 1
        self.human_steps += record.source is Source.HUMAN
        if self.parts.sink is not None:
            self.parts.sink.append(record, self.plant.frames() or None)

    def _cycle(self, _: int) -> bool:
        core, operator, mouse = self.parts.core, self.parts.operator, self.mouse
        core.cycle(self.plant.now())
        for _t, button in core.buttons:
            if button in _ENDS:
                self.end = button.value
        core.buttons.clear()
        if self.end:
            return False
        if operator is not None or mouse is not None:
            with self.plant.world():
                if operator is not None:
                    operator.apply()
                if mouse is not None:
                    mouse.apply()
        self.plant.advance()
        return True
