"""Differential inverse kinematics for one 7-DoF arm (damped least squares + posture task).

Used by the scripted experts (and later the Viser gizmo) to turn a tool-centre-point target
into joint targets. Pure numerics over `RobotModel`; no state between calls, so a caller can
re-solve from whatever state the robot is in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from control.robot.dynamics import RobotModel


@dataclass(frozen=True)
class IkConfig:
    iterations: int = 12  # Gauss-Newton steps per call (warm-started from the current pose)
    damping: float = 1e-3  # DLS damping: bounded steps near singularities
    rotation_weight: float = 0.3  # metres per radian: position matters more than orientation
    posture_gain: float = 0.05  # pull toward the rest posture in the null space
    max_step: float = 0.2  # rad per iteration, so one call never jumps across the workspace
    tolerance: float = 1e-4  # stop when the weighted error is this small


class ArmIk:
    """IK for the TCP of one arm; the other joints (other arm, torso, base) stay as given."""

    def __init__(self, model: RobotModel, side: str, config: IkConfig | None = None) -> None:
        self.model = model
        self.side = side
        self.config = config or IkConfig()
        names = model.robot.arm_joint_names(side)
        limits = model.robot.joint_limits()
        self.indices = np.array([model.joint_names.index(n) for n in names])
        self.lower = np.array([limits[n].lower for n in names])
        self.upper = np.array([limits[n].upper for n in names])
        self.frame = model.robot.tcp_frame(side)

    def solve(self, q: np.ndarray, target: pin.SE3, rest: np.ndarray | None = None,
              position_only: bool = False) -> tuple[np.ndarray, float]:
        """Joint vector (same layout as ``q``) with this arm moved toward ``target``, and the
        remaining position error in metres. Joint limits are respected."""
        cfg, idx = self.config, self.indices
        q = q.copy()
        weights = np.array([1, 1, 1] + [0.0 if position_only else cfg.rotation_weight] * 3)
        err_pos = np.inf
        for _ in range(cfg.iterations):
            pose = self.model.frame_pose(q, self.frame)
            err = np.concatenate([target.translation - pose.translation,
                                  pin.log3(target.rotation @ pose.rotation.T)])
            err_pos = float(np.linalg.norm(err[:3]))
            werr = weights * err
            if np.linalg.norm(werr) < cfg.tolerance:
                break
            jac = weights[:, None] * self.model.frame_jacobian(q, self.frame)[:, idx]
            jjt = jac @ jac.T + cfg.damping * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, werr)
            if rest is not None:
                null = np.eye(len(idx)) - jac.T @ np.linalg.solve(jjt, jac)
                dq += null @ (cfg.posture_gain * (rest - q[idx]))
            peak = np.abs(dq).max()
            if peak > cfg.max_step:
                dq *= cfg.max_step / peak
            q[idx] = np.clip(q[idx] + dq, self.lower, self.upper)
        return q, err_pos
