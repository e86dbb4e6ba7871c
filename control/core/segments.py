"""Which part of a take-over the person is in: recovery, then correction. Pure: times and
hand positions in, the segment out.

A take-over starts in recovery (undoing what the policy did wrong). It switches to
correction once, when the operator marks it (a button on the leader's handle, or the
console), or, when nobody marks it, at the end of the first retreat (`RetreatRule`): a
person who steps in pulls the hands back from where the policy had them and then goes on
with the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contract.episode import Segment


@dataclass(frozen=True)
class RetreatRule:
    """The end of a take-over's first retreat, from the hands' positions in the robot's
    frame: they moved at least ``least`` from where the take-over found them, then came
    back ``turn`` from the farthest they went, or held still (within ``still``) for
    ``still_for``. Hands that have not gone ``least`` away within ``no_retreat_after`` did
    not retreat: the person corrects from where they are."""

    least: float = 0.03  # m
    turn: float = 0.02  # m: more than a hand's tremor and the arm's give at a stop
    still: float = 0.005  # m
    still_for: float = 0.3  # s
    no_retreat_after: float = 1.0  # s

    def __post_init__(self) -> None:
        if not (self.least > 0 and self.turn > 0 and self.still > 0 and self.still_for > 0
                and self.no_retreat_after > 0):
            raise ValueError(f"a retreat rule's distances and times must be positive: {self}")


class _Retreat:
    def __init__(self, rule: RetreatRule, t: float, hands: np.ndarray) -> None:
        self.rule = rule
        self.start, self.origin = t, hands.copy()
        self.farthest = 0.0
        self.still_at, self.still_since = hands.copy(), t

    def ended(self, t: float, hands: np.ndarray) -> bool:
        r = self.rule
        away = float(np.max(np.linalg.norm(hands - self.origin, axis=-1)))
        self.farthest = max(self.farthest, away)
        if float(np.max(np.linalg.norm(hands - self.still_at, axis=-1))) > r.still:
            self.still_at, self.still_since = hands.copy(), t
        if self.farthest < r.least:
            return t - self.start >= r.no_retreat_after
        return away <= self.farthest - r.turn or t - self.still_since >= r.still_for


class TakeOverSegments:
    """The segment of the take-over in progress (`Segment.NONE` outside one). ``rule``:
    the retreat that ends recovery when nobody marks it; None: only a mark does (an
    operator that always marks, as the simulated one does)."""

    def __init__(self, rule: RetreatRule | None = RetreatRule()) -> None:
        self.rule = rule
        self.current = Segment.NONE
        self._pending = False  # the take-over began; its first hand positions are awaited
        self._retreat: _Retreat | None = None

    def take_over(self) -> None:
        self.current, self._pending, self._retreat = Segment.RECOVERY, True, None

    def end(self) -> None:
        self.current, self._pending, self._retreat = Segment.NONE, False, None

    def mark(self) -> bool:
        """The operator says recovery is over; whether that changed anything (once per
        take-over, and only in one)."""
        if self.current is not Segment.RECOVERY:
            return False
        self.current, self._retreat = Segment.CORRECTION, None
        return True

    def update(self, t: float, hands: np.ndarray) -> bool:
        """At each recorded step of a take-over, with the hands' positions (sides × 3);
        whether the retreat just ended the recovery."""
        if self.current is not Segment.RECOVERY or self.rule is None:
            return False
        if self._pending or self._retreat is None:
            self._pending = False
            self._retreat = _Retreat(self.rule, t, np.asarray(hands, float))
            return False
        if self._retreat.ended(t, np.asarray(hands, float)):
            self.current, self._retreat = Segment.CORRECTION, None
            return True
        return False
