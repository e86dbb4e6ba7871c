"""The bilateral leader/follower control law (paper eq. 1–2) as MIT motor commands. Pure.

    tau_L = alpha*Kp*(th_F - th_L) + beta*Kd*(dth_F - dth_L) + g_L(q_L) [+ inertia comp]
    tau_F =       Kp*(th_L - th_F) +      Kd*(dth_L - dth_F) [+ g_F(q_F)]

Both are PD laws around the other arm's state, so each is one MIT command (position,
velocity, kp, kd, feed-forward torque) that the motor firmware closes at its own rate with
its freshest encoder reading. Leader and follower arm joints share names and order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from control.core.devices import JointState, MotorCommand

# Follower position-tracking gains per arm joint, shoulder to wrist (MIT kp ≤ 500, kd ≤ 5):
# stiff enough to track within millimetres under the arm's own load, soft enough to stay
# compliant on contact (QDD arms are meant to give).
FOLLOWER_ARM_KP = (260.0, 260.0, 160.0, 160.0, 40.0, 40.0, 40.0)
FOLLOWER_ARM_KD = (5.0, 5.0, 3.0, 3.0, 0.8, 0.8, 0.8)


@dataclass(frozen=True)
class FollowerGains:
    """The follower's position-tracking gains, written once: the controller's and the task
    environment's (the expert's replay) are these."""

    arm_kp: tuple[float, ...] = FOLLOWER_ARM_KP  # per arm joint, shoulder to wrist
    arm_kd: tuple[float, ...] = FOLLOWER_ARM_KD
    gripper_kp: float = 3000.0  # N/m: saturates at the 25 N grip force when squeezing
    gripper_kd: float = 30.0
    torso_kp: float = 20000.0  # N/m: the gantry is a stiff position axis
    torso_kd: float = 3000.0

    def per_joint(self, names: Sequence[str], arm_suffixes: Sequence[str]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """kp and kd for each of ``names`` (the follower's joints): `*_gripper`,
        `torso_lift`, else the arm joint `<side>_<suffix>` (``arm_suffixes``: one arm's
        joints, shoulder to wrist, as the arm gains are)."""
        if len(self.arm_kp) != len(arm_suffixes) or len(self.arm_kd) != len(arm_suffixes):
            raise ValueError(f"{len(arm_suffixes)} arm joints, but {len(self.arm_kp)} kp "
                             f"and {len(self.arm_kd)} kd")
        kp, kd = [], []
        for name in names:
            if name.endswith("_gripper"):
                kp.append(self.gripper_kp)
                kd.append(self.gripper_kd)
            elif name == "torso_lift":
                kp.append(self.torso_kp)
                kd.append(self.torso_kd)
            else:
                i = list(arm_suffixes).index(name.split("_", 1)[1])
                kp.append(self.arm_kp[i])
                kd.append(self.arm_kd[i])
        return np.array(kp), np.array(kd)


@dataclass(frozen=True)
class BilateralGains:
    kp: np.ndarray  # follower stiffness per arm joint (N·m/rad); the leader feels alpha·kp
    kd: np.ndarray  # follower damping per arm joint (N·m·s/rad); the leader feels beta·kd
    alpha: float = 0.3  # share of the follower's position-error force fed back to the operator
    beta: float = 0.3  # share of the damping force fed back
    inertia_compensation: float = 0.0  # fraction of the leader's own inertia cancelled (0–0.8)

    def __post_init__(self) -> None:
        if not (0.0 <= self.alpha <= 1.0 and 0.0 <= self.beta <= 1.0):
            raise ValueError("alpha and beta must lie in [0, 1]")
        if not 0.0 <= self.inertia_compensation <= 0.8:
            raise ValueError("inertia compensation above 0.8 of the leader's inertia is unstable")
        if np.any(np.asarray(self.kp) < 0) or np.any(np.asarray(self.kd) < 0):
            raise ValueError("gains must be non-negative")

    def with_feedback(self, alpha: float, beta: float) -> BilateralGains:
        return replace(self, alpha=alpha, beta=beta)


def arm_gains(n_arms: int = 2, alpha: float = 0.3, beta: float = 0.3) -> BilateralGains:
    return BilateralGains(np.tile(FOLLOWER_ARM_KP, n_arms), np.tile(FOLLOWER_ARM_KD, n_arms),
                          alpha, beta)


def follower_command(leader: JointState, gravity_follower: np.ndarray,
                     gains: BilateralGains) -> MotorCommand:
    """Eq. 2: the follower tracks the leader, with gravity feed-forward."""
    return tracking_command(leader.position, leader.velocity, gains.kp, gains.kd,
                            gravity_follower)


def leader_command(follower: JointState, gravity_leader: np.ndarray, gains: BilateralGains,
                   inertia_torque: np.ndarray | None = None) -> MotorCommand:
    """Eq. 1: the operator feels alpha/beta of the follower's tracking force; the leader's
    own weight (and optionally part of its inertia) is compensated."""
    torque = np.asarray(gravity_leader, float).copy()
    if inertia_torque is not None:
        torque += inertia_torque
    return MotorCommand(follower.position.copy(), follower.velocity.copy(),
                        gains.alpha * np.asarray(gains.kp, float),
                        gains.beta * np.asarray(gains.kd, float), torque)


def tracking_command(target: np.ndarray, velocity: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                     gravity: np.ndarray) -> MotorCommand:
    """A joint group following a target trajectory (policy actions, the leader tracking the
    follower in POLICY mode), with gravity feed-forward."""
    return MotorCommand(np.asarray(target, float).copy(), np.asarray(velocity, float).copy(),
                        np.asarray(kp, float).copy(), np.asarray(kd, float).copy(),
                        np.asarray(gravity, float).copy())


def inertia_torque(mass_matrix: np.ndarray, acceleration: np.ndarray, fraction: float
                   ) -> np.ndarray:
    """Torque that cancels ``fraction`` of the leader's inertia along its measured
    acceleration, so the operator pushes less mass. Positive feedback: keep fraction < 1 and
    feed a low-passed acceleration."""
    return fraction * (mass_matrix @ acceleration)


class AccelerationEstimate:
    """First-order low-passed finite difference of joint velocity."""

    def __init__(self, n: int, cutoff_hz: float = 15.0) -> None:
        self.cutoff_hz = cutoff_hz
        self.value = np.zeros(n)
        self._last_velocity: np.ndarray | None = None
        self._last_t = 0.0

    def update(self, velocity: np.ndarray, t: float) -> np.ndarray:
        if self._last_velocity is not None and t > self._last_t:
            dt = t - self._last_t
            raw = (velocity - self._last_velocity) / dt
            a = dt / (dt + 1.0 / (2 * np.pi * self.cutoff_hz))
            self.value = self.value + a * (raw - self.value)
        self._last_velocity = velocity.copy()
        self._last_t = t
        return self.value
