"""What the follower, the leader and the base are commanded in one joint cycle. Pure.

Each mode names what it wants (`Wanted`: the follower's joint targets and feed-forward
velocity, the base's velocity, the leader's own command); one shaping step then turns the
follower's part into what is sent, whatever the mode: clamped into the joint limits,
rate-limited to a speed per joint, and blended from the last target over a hand-over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.core import bilateral
from control.core.devices import JointState, MotorCommand


@dataclass(frozen=True)
class Joints:
    """Where the follower's joint groups sit in its joint vector (the action layout)."""

    arm: np.ndarray  # both arms' joints, in the leader's order
    grip: np.ndarray  # the grippers, one per arm
    torso: int

    def arms_of(self, state: JointState) -> JointState:
        """The arm joints' part of a follower reading (what the leader mirrors)."""
        a = self.arm
        return JointState(state.position[a], state.velocity[a], state.torque[a], state.stamp)


@dataclass
class Wanted:
    target: np.ndarray  # follower joint targets
    velocity: np.ndarray  # their feed-forward velocity
    base: np.ndarray  # (vx, vy, wz)
    leader: MotorCommand


def hold(held: np.ndarray, leader: MotorCommand) -> Wanted:
    """The follower holds ``held``; the base stands still."""
    return Wanted(held, np.zeros(len(held)), np.zeros(3), leader)


def teleop(held: np.ndarray, lead: JointState, joints: Joints, *, gripper: np.ndarray,
           torso: float | None, base: np.ndarray, open_width: float,
           leader: MotorCommand) -> Wanted:
    """The follower's arms follow the leader's (position and velocity); the handle's
    triggers close the grippers (``gripper``, one per arm: 0 open … 1 closed), its axes
    drive the torso (None: it stays) and the base."""
    target = held.copy()
    velocity = np.zeros(len(held))
    target[joints.arm] = lead.position
    velocity[joints.arm] = lead.velocity
    target[joints.grip] = open_width * (1.0 - gripper)
    if torso is not None:
        target[joints.torso] = torso
    return Wanted(target, velocity, np.asarray(base, float).copy(), leader)


def policy(proposal: np.ndarray, joints_of: np.ndarray, base_of: np.ndarray,
           leader: MotorCommand) -> Wanted:
    """The policy's proposed action: joint targets (``joints_of``) and base velocity
    (``base_of``), no feed-forward."""
    return Wanted(np.array(joints_of, float), np.zeros(len(joints_of)),
                  np.array(base_of, float), leader)


def leader_tracking(follower: JointState, joints: Joints, kp: np.ndarray, kd: np.ndarray,
                    gravity: np.ndarray) -> MotorCommand:
    """The leader tracks the follower's arms stiffly (POLICY: a take-over starts aligned)."""
    return bilateral.tracking_command(follower.position[joints.arm],
                                      follower.velocity[joints.arm], kp, kd, gravity)


@dataclass(frozen=True)
class Blend:
    """A hand-over: the target moves from ``origin`` to the new source's over ``duration``
    s from ``start``."""

    origin: np.ndarray
    start: float
    duration: float

    def weight(self, now: float) -> float:
        """The origin's share at ``now``: 1 at the start, 0 from ``duration`` on."""
        if self.duration <= 0:
            return 0.0
        return max(0.0, 1.0 - (now - self.start) / self.duration)


def shape(wanted: np.ndarray, velocity: np.ndarray, last: np.ndarray, lower: np.ndarray,
          upper: np.ndarray, max_step: np.ndarray, blend_weight: float = 0.0,
          blend_origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The target sent, and its feed-forward velocity: ``wanted`` clamped into [lower,
    upper], then moved at most ``max_step`` from ``last`` (never faster than a joint may
    go), then blended with ``blend_origin`` by ``blend_weight``. A joint held back by the
    clamp or the rate limit gets no feed-forward (it would push into the limit), and the
    blend scales the feed-forward down with the new source's share."""
    clamped = np.clip(wanted, lower, upper)
    target = last + np.clip(clamped - last, -max_step, max_step)
    velocity = np.where(np.abs(target - wanted) > 1e-12, 0.0, velocity)
    if blend_weight > 0 and blend_origin is not None:
        target = blend_weight * blend_origin + (1 - blend_weight) * target
        velocity = velocity * (1 - blend_weight)
    return target, velocity


class FollowerTarget:
    """The follower's target from cycle to cycle: where it holds still, the hand-over blend
    in progress, and the last target sent, from which the next one is rate-limited."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, blend_seconds: float) -> None:
        self._lower, self._upper = lower, upper
        self._blend_seconds = blend_seconds
        self.last: np.ndarray | None = None  # None: nothing sent since the start or SAFE
        self._hold: np.ndarray | None = None
        self._blend: Blend | None = None
        self.blend_weight = 0.0  # the previous source's share in the last target sent

    def start_blend(self, now: float) -> None:
        """From now on the target moves from the last one to the new source's (a mode
        switch, or a policy resuming after a hold)."""
        self._blend = None if self.last is None else Blend(self.last, now, self._blend_seconds)

    def held(self, position: np.ndarray) -> np.ndarray:
        """Where to hold still: the last target, or the reading when there is none."""
        if self._hold is None:
            self._hold = (self.last if self.last is not None else position).copy()
        return self._hold.copy()

    def let_go(self) -> None:
        """Stop holding: the next hold starts wherever the target is by then."""
        self._hold = None

    def hold_at(self, target: np.ndarray) -> None:
        self.last = np.array(target, float)
        self._hold = None

    def clear(self) -> None:
        """SAFE: nothing is commanded; a restart begins from the readings."""
        self.last = None

    def shape(self, now: float, wanted: Wanted, position: np.ndarray, max_step: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """The target and feed-forward velocity sent this cycle (`shape`)."""
        last = self.last if self.last is not None else position.copy()
        blend = self._blend
        self.blend_weight = blend.weight(now) if blend is not None else 0.0
        if blend is not None and self.blend_weight <= 0:
            self._blend = None
        target, velocity = shape(wanted.target, wanted.velocity, last, self._lower,
                                 self._upper, max_step, self.blend_weight,
                                 blend.origin if blend is not None else None)
        self.last = target.copy()
        return target, velocity
