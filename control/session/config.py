"""What a control session is asked to do, and how it says no."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np

from control.core.controller import ControllerConfig
from control.core.policy_rate import StepRecord
from control.operators.simulated import OperatorConfig
from control.policy.runner import RunnerConfig
from control.tasks.base import Split

# Who holds the leader: the simulated operator, a person at the keyboard, the console's
# buttons through the server (nobody's hand in simulation), or nobody.
OperatorKind = Literal["simulated", "keyboard", "server", "none"]

HELP_WINDOW = 1.0  # s: a take-over this soon after a help request answered it


class PolicyLoadError(Exception):
    """The policy a start command names could not be fetched or loaded."""


class ReplayRefused(RuntimeError):
    """A replay the session cannot show now (no 3D view, or an episode running)."""


class RobotInSafe(Exception):
    """An episode was asked for while the robot is stopped (SAFE): before it, or while it
    was being set up (an e-stop during a policy download); it needs a reset first."""


class EpisodeSink(Protocol):
    """Where recorded steps go (the recorder); one instance per episode."""

    def append(self, record: StepRecord, frames: dict[str, np.ndarray] | None) -> None: ...

    def finish(self, outcome: dict[str, object]) -> str | None: ...

    def discard(self) -> None: ...


SinkFactory = Callable[[int, dict[str, object]], EpisodeSink]


@dataclass(frozen=True)
class SimRunConfig:
    task: str
    episodes: int = 1
    seed: int = 0
    split: Split = "train"
    operator: OperatorKind = "simulated"
    realtime: bool = False  # pace to the wall clock (a person in the loop)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    operator_config: OperatorConfig = field(default_factory=OperatorConfig)
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    image_size: tuple[int, int] | None = None  # wrist frames recorded per step
    episode_seconds: float | None = None  # default: the task's step limit

    @property
    def core(self) -> ControllerConfig:
        """The control core's settings: the simulated operator marks each recovery's end
        from its expert's plan, so no retreat rule guesses it."""
        if self.operator == "simulated":
            return replace(self.controller, retreat=None)
        return self.controller
