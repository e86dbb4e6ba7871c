"""Who drives the robot: the mode state machine. Pure: events in, transitions out.

IDLE    follower holds still, leader floats (gravity compensated)
TELEOP  the person drives the leader; the follower follows (bilateral, light leader gains)
POLICY  the policy drives the follower; the leader tracks the follower stiffly, so a
        take-over starts from two arms that are already aligned
SAFE    fault, limit or e-stop: damping only, never limp; leaves only by an explicit reset

Take-over (button or grab) goes POLICY → TELEOP; release goes TELEOP → POLICY when a policy
is deployed. Neither waits for anything: a transition takes effect in the cycle it happens.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

# The codes are part of the episode format (recorded per step), so they are defined there.
from contract.episode import Mode, Source

__all__ = ["Event", "Mode", "ModeMachine", "Source", "Transition", "source_of", "step_label"]


def source_of(mode: Mode) -> Source:
    """Who drives in ``mode``."""
    return {Mode.TELEOP: Source.HUMAN, Mode.POLICY: Source.POLICY}.get(mode, Source.NONE)


def step_label(driving: Source, handing_over: Source, blend_weight: float
               ) -> tuple[Source, float]:
    """A recorded step's source and the person's share of its action.

    ``blend_weight``: the share of the hand-over's origin (the target ``handing_over`` left)
    in the action sent. While it is above 0 and the source changed, the action is a mix
    that nobody gave as such: BLEND, with the person's part of the mix as its share. A
    policy resuming after a hold of its own is not a hand-over, and nobody drives in IDLE
    or SAFE whatever was blended."""
    human = float(driving is Source.HUMAN)
    if blend_weight <= 0 or handing_over is driving or driving is Source.NONE:
        return driving, human
    share = blend_weight * float(handing_over is Source.HUMAN) + (1.0 - blend_weight) * human
    return Source.BLEND, min(1.0, max(0.0, share))


class Event(enum.Enum):
    START_TELEOP = "start_teleop"
    START_POLICY = "start_policy"
    TAKE_OVER = "take_over"  # button on the handle, console, or a detected grab
    RELEASE = "release"
    STOP = "stop"  # back to IDLE
    FAULT = "fault"  # watchdog, limit, bus error
    ESTOP = "estop"
    RESET = "reset"  # leave SAFE once the cause is gone


@dataclass(frozen=True)
class Transition:
    before: Mode
    after: Mode
    event: Event
    accepted: bool
    reason: str = ""

    @property
    def changed(self) -> bool:
        return self.before != self.after


class ModeMachine:
    def __init__(self) -> None:
        self.mode = Mode.IDLE
        self.policy_deployed = False
        self.fault_active = False

    @property
    def source(self) -> Source:
        return source_of(self.mode)

    def handle(self, event: Event) -> Transition:
        before = self.mode
        after, reason = self._next(event)
        accepted = not reason
        if accepted:
            self.mode = after
        return Transition(before, self.mode, event, accepted, reason)

    def _next(self, event: Event) -> tuple[Mode, str]:
        mode = self.mode
        if event in (Event.FAULT, Event.ESTOP):
            self.fault_active = True
            return Mode.SAFE, ""
        if mode is Mode.SAFE:
            if event is Event.RESET:
                self.fault_active = False
                return Mode.IDLE, ""
            return mode, "in SAFE: reset first"
        if event is Event.RESET:
            return mode, ""
        if event is Event.STOP:
            return Mode.IDLE, ""
        if event is Event.START_TELEOP:
            return Mode.TELEOP, ""
        if event is Event.START_POLICY:
            if not self.policy_deployed:
                return mode, "no policy deployed"
            return Mode.POLICY, ""
        if event is Event.TAKE_OVER:
            if mode in (Mode.POLICY, Mode.TELEOP):  # in TELEOP the person already drives
                return Mode.TELEOP, ""
            return mode, f"take-over only from POLICY, not {mode.name}"
        if event is Event.RELEASE:
            if mode is not Mode.TELEOP:
                return mode, f"release only from TELEOP, not {mode.name}"
            if not self.policy_deployed:
                return mode, "no policy to hand back to"
            return Mode.POLICY, ""
        return mode, f"unknown event {event}"
