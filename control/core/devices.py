"""The device interface that the simulation and the hardware backends both implement.

A joint device is a set of QDD motors driven with MIT-style commands (position, velocity,
kp, kd, feed-forward torque) and reporting position, velocity and a torque estimate. The
mobile base is a velocity device. The control loop sees only these types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:  # control.core.safety reads JointState from here
    from control.core.safety import Fault


@dataclass(frozen=True)
class JointState:
    position: np.ndarray  # rad (m for prismatic joints)
    velocity: np.ndarray  # rad/s (m/s)
    torque: np.ndarray  # N·m (N): the motor's own estimate, from its current
    stamp: float  # device time of the reading (s)


@dataclass(frozen=True)
class MotorCommand:
    """Per-joint torque = kp·(position − q) + kd·(velocity − q̇) + torque, clamped by the motor."""

    position: np.ndarray
    velocity: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    torque: np.ndarray

    @classmethod
    def pd(cls, position: np.ndarray, kp: np.ndarray, kd: np.ndarray,
           torque: np.ndarray | None = None, velocity: np.ndarray | None = None
           ) -> MotorCommand:
        n = len(position)
        return cls(np.asarray(position, float),
                   np.zeros(n) if velocity is None else np.asarray(velocity, float),
                   np.broadcast_to(np.asarray(kp, float), (n,)).copy(),
                   np.broadcast_to(np.asarray(kd, float), (n,)).copy(),
                   np.zeros(n) if torque is None else np.asarray(torque, float))

    @classmethod
    def torques(cls, torque: np.ndarray) -> MotorCommand:
        n = len(torque)
        return cls(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.asarray(torque, float))

    @classmethod
    def damping(cls, n: int, kd: float | np.ndarray) -> MotorCommand:
        """The SAFE command: no stiffness, only damping, so the arm sinks slowly, never drops."""
        return cls(np.zeros(n), np.zeros(n), np.zeros(n),
                   np.broadcast_to(np.asarray(kd, float), (n,)).copy(), np.zeros(n))

    def __len__(self) -> int:
        return len(self.position)


@dataclass(frozen=True)
class BaseState:
    pose: np.ndarray  # odometry x, y (m), yaw (rad) in the start frame
    velocity: np.ndarray  # body frame: forward, lateral (m/s), yaw rate (rad/s)
    stamp: float


class JointDevice(Protocol):
    """Motors of one arm group (follower arms, leader arms)."""

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    def read(self) -> JointState: ...

    def write(self, command: MotorCommand) -> None: ...

    def faults(self) -> list[Fault]:
        """What the motors report of themselves (an error code: over-temperature, an
        encoder), read every cycle by the control core's safety; simulated motors, none."""
        ...

    def clear_fault(self) -> None:
        """A reset at the robot: forget a fault the device latched, so that its next
        reading tells whether the cause is still there."""
        ...


class BaseDevice(Protocol):
    """Omnidirectional base, commanded in its own frame."""

    @property
    def max_speed(self) -> float: ...

    def read(self) -> BaseState: ...

    def write(self, forward: float, lateral: float, yaw_rate: float) -> None: ...

    def faults(self) -> list[Fault]:
        """What the base reports of itself (its e-stop, error bits, lost feedback)."""
        ...

    def clear_fault(self) -> None:
        """A reset at the robot: forget a latched fault (the base after a feedback
        timeout)."""
        ...


def base_command(forward: float, lateral: float, yaw_rate: float, max_speed: float
                 ) -> np.ndarray:
    """A base velocity command as every base device takes it: (forward, lateral, yaw
    rate), its planar speed scaled down to ``max_speed`` with its direction kept; a NaN
    or inf is refused (ValueError)."""
    cmd = np.array([forward, lateral, yaw_rate], float)
    if not np.all(np.isfinite(cmd)):
        raise ValueError("base command holds NaN or inf")
    speed = math.hypot(cmd[0], cmd[1])
    if speed > max_speed:
        cmd[:2] *= max_speed / speed
    return cmd
