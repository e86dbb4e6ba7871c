"""Kinematics and dynamics over the Pinocchio model, in actuated-joint order.

Everything outside this module speaks `RobotDescription.actuated_joint_names` order; the
mapping to Pinocchio's coordinates (mimic fingers folded in) lives here only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from control.robot import models
from control.robot.description import RobotDescription


class RobotModel:
    def __init__(self, robot: RobotDescription, joint_names: Sequence[str] | None = None) -> None:
        """``joint_names``: the subset (and order) the caller's vectors use; joints not named
        stay at the values given to `set_fixed`."""
        self.robot = robot
        self.model = models.pinocchio_model(robot)
        self.data = self.model.createData()
        self.joint_names = tuple(joint_names or robot.actuated_joint_names)
        self._q_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q
                                for n in self.joint_names])
        self._v_idx = np.array([self.model.joints[self.model.getJointId(n)].idx_v
                                for n in self.joint_names])
        self._q = pin.neutral(self.model)
        self._frames: dict[str, int] = {}

    def set_fixed(self, positions: dict[str, float]) -> None:
        """Positions of joints outside ``joint_names`` (e.g. the base when only arms move)."""
        for name, value in positions.items():
            self._q[self.model.joints[self.model.getJointId(name)].idx_q] = value

    def full_q(self, q: np.ndarray) -> np.ndarray:
        out = self._q.copy()
        out[self._q_idx] = q
        return out

    def frame_id(self, frame: str) -> int:
        fid = self._frames.get(frame)
        if fid is None:
            fid = self._frames[frame] = self.model.getFrameId(frame)
        return fid

    def gravity(self, q: np.ndarray) -> np.ndarray:
        tau = pin.computeGeneralizedGravity(self.model, self.data, self.full_q(q))
        return tau[self._v_idx]

    def damping(self) -> np.ndarray:
        """Viscous joint friction (N·m·s/rad), as the description gives it to MuJoCo too."""
        return np.asarray(self.model.damping)[self._v_idx].copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        m = pin.crba(self.model, self.data, self.full_q(q))
        m = np.triu(m) + np.triu(m, 1).T
        return m[np.ix_(self._v_idx, self._v_idx)]

    def coriolis_matrix(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        full_v = np.zeros(self.model.nv)
        full_v[self._v_idx] = v
        c = pin.computeCoriolisMatrix(self.model, self.data, self.full_q(q), full_v)
        return c[np.ix_(self._v_idx, self._v_idx)]

    def frame_pose(self, q: np.ndarray, frame: str) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, self.full_q(q))
        return self.data.oMf[self.frame_id(frame)].copy()

    def frame_poses(self, q: np.ndarray, frames: Sequence[str]) -> list[pin.SE3]:
        pin.framesForwardKinematics(self.model, self.data, self.full_q(q))
        return [self.data.oMf[self.frame_id(f)].copy() for f in frames]

    def frame_jacobian(self, q: np.ndarray, frame: str) -> np.ndarray:
        """6×n world-aligned Jacobian at the frame (linear; angular), columns in our order."""
        j = pin.computeFrameJacobian(self.model, self.data, self.full_q(q), self.frame_id(frame),
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return j[:, self._v_idx]
