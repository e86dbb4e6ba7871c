"""The labels of each recorded step: who drove, the person's share of the action (a
hand-over's blend mixes two), and which part of a take-over it is (recovery, correction).

The control core tells it of mode changes and marks; at every recorded step it reads the
blend weight the follower's target was sent with and, while a take-over recovers, where the
hands are (for the retreat that ends recovery when nobody marks it).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from contract.episode import Segment
from control.core.modes import Mode, Source, Transition, source_of, step_label
from control.core.segments import RetreatRule, TakeOverSegments
from control.robot.description import ARM_SIDES, RobotDescription
from control.robot.dynamics import RobotModel


class StepLabel(NamedTuple):
    source: Source
    human_share: float  # the person's share of the action (modes.step_label)
    segment: Segment = Segment.NONE


class StepLabels:
    def __init__(self, model: RobotModel, robot: RobotDescription,
                 retreat: RetreatRule | None) -> None:
        """``retreat``: ends recovery when nobody marks it; None: only a mark does."""
        self.segments = TakeOverSegments(retreat)
        self._model = model
        self._tcps = [robot.tcp_frame(s) for s in ARM_SIDES]
        self._handing_over = Source.NONE  # who drove before the last blend started

    def changed(self, tr: Transition) -> None:
        """A mode change (the follower's target blends from what it was)."""
        self._handing_over = source_of(tr.before)
        if tr.before is Mode.POLICY and tr.after is Mode.TELEOP:
            self.segments.take_over()
        elif tr.after is not Mode.TELEOP:
            self.segments.end()

    def resumed(self) -> None:
        """The policy drives again after holding still: its own blend, no hand-over."""
        self._handing_over = Source.POLICY

    def mark(self) -> tuple[str, str]:
        """The operator marks the end of recovery: what they are told (an alert's kind and
        message)."""
        if self.segments.mark():
            return "correction", "recovery over (marked)"
        return "refused", "mark: no take-over is recovering"

    def label(self, now: float, driving: Source, blend_weight: float,
              position: np.ndarray) -> tuple[StepLabel, bool]:
        """This step's label, and whether the end of a retreat just ended recovery."""
        retreated = False
        if self.segments.current is Segment.RECOVERY and self.segments.rule is not None:
            hands = np.stack([p.translation for p in self._model.frame_poses(position,
                                                                             self._tcps)])
            retreated = self.segments.update(now, hands)
        source, share = step_label(driving, self._handing_over, blend_weight)
        return StepLabel(source, share, self.segments.current), retreated
