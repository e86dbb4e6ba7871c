"""The control core's work at the policy rate, inside its joint-rate cycle.

Every policy period the observation is built from the cycle's readings and what is known
of the world (task objects), handed to the policy runner, the copilot's doubt about the
running chunk is checked (a help request), and the step is recorded: the follower and
leader as read, what the follower was commanded, what the policy proposed, who drove.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from contract.episode import Segment
from control.core.devices import BaseState, JointState
from control.core.labels import StepLabel
from control.core.modes import Mode, Source
from control.core.policy_watch import PolicyWatch
from control.policy.chunking import ChunkStep
from control.policy.runner import PolicyRunner
from control.tasks.base import Observation

ObjectsFn = Callable[[], dict[str, np.ndarray]]


@dataclass
class StepRecord:
    """What one recorded step holds (DESIGN §9); `fields()` is the recorder's row."""

    t: float
    observation: Observation
    follower: JointState
    leader: JointState
    action: np.ndarray  # what the follower was commanded (ActionLayout)
    proposal: np.ndarray  # what the policy proposed (NaN when it had nothing)
    source: Source
    mode: Mode
    doubt: float = float("nan")  # the policy's doubt about the chunk it ran (NaN: none)
    human_share: float = 0.0  # the person's share of the action (modes.step_label)
    # A chunk switch since the step before, or the robot standing.
    chunk: ChunkStep = field(default_factory=ChunkStep)
    segment: Segment = Segment.NONE  # which part of a take-over (control.core.segments)


class PolicyRate:
    def __init__(self, period: float, action_size: int, objects: ObjectsFn,
                 watch: PolicyWatch, alert: Callable[[float, str, str], None]) -> None:
        self.period = period
        self.next_at = 0.0  # the core's time of the next observation
        self._size, self._objects, self._watch, self._alert = action_size, objects, watch, alert
        self.last_proposal = np.full(action_size, np.nan)
        self.on_step: Callable[[StepRecord], None] | None = None
        # Called with the observation and the policy's current proposal.
        self.on_observation: Callable[[Observation, np.ndarray | None], None] | None = None

    def due(self, now: float) -> bool:
        """Whether this cycle observes; the schedule skips ahead rather than catch up."""
        if now + 1e-9 < self.next_at:
            return False
        self.next_at = max(self.next_at + self.period, now)
        return True

    def tick(self, now: float, readings: tuple[JointState, JointState, BaseState],
             proposal: np.ndarray | None, runner: PolicyRunner | None, mode: Mode,
             label: StepLabel, action: np.ndarray) -> None:
        """``label``: who drove this step, the person's share of its action, and which
        part of a take-over it is."""
        f, lead, b = readings
        obs = Observation(now, f.position.copy(), f.velocity.copy(), b.pose.copy(),
                          b.velocity.copy(), self._objects())
        step = ChunkStep()
        if runner is not None:
            runner.observe(obs)
            proposal = runner.proposal(now)
            step = runner.take_step()
        chunk = runner.current_chunk() if runner is not None else None
        doubt = chunk.doubt if chunk is not None and chunk.doubt is not None else float("nan")
        message = self._watch.help(now, mode is Mode.POLICY, doubt,
                                   chunk.doubt_arm if chunk is not None else None)
        if message is not None:
            self._alert(now, "help", message)
        if self.on_observation is not None:
            self.on_observation(obs, proposal)
        self.last_proposal = (proposal.copy() if proposal is not None
                              else np.full(self._size, np.nan))
        if self.on_step is not None:
            self.on_step(StepRecord(now, obs, f, lead, action.copy(),
                                    self.last_proposal.copy(), label.source, mode, doubt,
                                    label.human_share, step, label.segment))
