"""The leader arm outside TELEOP's bilateral law: what the control core reads from it and how
it moves it on its own.

While the policy drives, the leader tracks the follower stiffly, so that a take-over starts
from two arms that are already aligned, and the momentum observer reads a hand on its
handle (a grab). At a safe start, the follower holds while the leader's setpoint ramps onto
it; only then does the person (or the policy) get the arm.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from control.core import bilateral
from control.core.devices import JointState, MotorCommand
from control.core.safety import (
    GrabConfig,
    GrabDetector,
    MomentumObserver,
    alignment_error,
    limits_for,
    ramp_toward,
)
from control.robot.description import RobotDescription
from control.robot.dynamics import RobotModel

ALIGNED = 0.02  # rad: the leader counts as on the follower (and a start needs no ramp)


class LeaderArm:
    def __init__(self, robot: RobotDescription, names: Sequence[str], kp: np.ndarray,
                 kd: np.ndarray, grab: GrabConfig, align_step: float) -> None:
        self.model = RobotModel(robot, list(names))
        self.limits = limits_for(names, robot.joint_limits())
        self.kp, self.kd = kp, kd  # tracking gains, stiffer than TELEOP's feedback
        self.grab = GrabDetector(grab)
        self.acceleration = bilateral.AccelerationEstimate(len(names))
        self.observer = MomentumObserver(len(names), grab.observer_gain, self.model.damping())
        self._align_step = align_step  # rad per cycle of the safe start's ramp
        self._setpoint: np.ndarray | None = None  # None: not aligning

    @property
    def aligning(self) -> bool:
        return self._setpoint is not None

    def reset_contact(self) -> None:
        """Forget what was felt: a mode change starts the grab detection afresh."""
        self.grab.reset()
        self.observer.reset()

    def grabbed(self, now: float, lead: JointState) -> bool:
        m = self.model
        q, v = lead.position, lead.velocity
        external = self.observer.update(now, m.mass_matrix(q), m.coriolis_matrix(q, v),
                                        m.gravity(q), v, lead.torque)
        return self.grab.update(external, now)

    def begin_alignment(self, lead: JointState, arm_q: np.ndarray) -> None:
        """Start the ramp, unless the leader is already on the follower."""
        if alignment_error(lead.position, arm_q) > ALIGNED:
            self._setpoint = lead.position.copy()

    def _hold_at(self, q: np.ndarray, gravity: np.ndarray) -> MotorCommand:
        return bilateral.tracking_command(q, np.zeros(len(q)), self.kp, self.kd, gravity)

    def align(self, lead: JointState, arm_q: np.ndarray, gravity: np.ndarray) -> MotorCommand:
        """One step of the ramp onto the follower's arms; alignment ends once the setpoint
        is there and the leader with it."""
        start = lead.position if self._setpoint is None else self._setpoint
        self._setpoint = ramp_toward(start, arm_q, self._align_step)
        if (alignment_error(self._setpoint, arm_q) < 1e-9
                and alignment_error(lead.position, arm_q) < ALIGNED):
            self._setpoint = None
            self.observer.reset()
            return self._hold_at(start, gravity)
        return self._hold_at(self._setpoint, gravity)
