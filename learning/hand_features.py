"""The hands' poses as observation features, from the joints by forward kinematics.

A policy that sees only joint angles must learn where its hands are through the kinematics
of two 7-joint arms on a lifting torso and a moving base. Where a task's success hangs on
the hands' place (close the grippers when both are down at the part; keep them the part's
length apart while they carry it), it learns the grasp's timing and the hold's rigidity
poorly: a `transport` policy on joints alone closed its grippers at the pre-grasp height
and pulled the beam out of its grip on the way (docs/experiments.md). The features here
say the same things in the hands' own terms, as robomimic's low-dimensional observations
do (end-effector pose, object relative to it):

- ``hand_poses``: each hand's tool centre point (left, then right), position (3) and the
  first two columns of its rotation matrix (6, continuous, unlike a quaternion's sign), in
  the world frame;
- ``hand_gap``: the right TCP's position minus the left's (3): what a two-handed hold keeps
  constant;
- ``hand_to_<object>``: for each of the task's objects recorded as a place
  (``object_<name>_pose`` or ``object_<name>_position`` columns, position first), its
  position minus each TCP's (left, then right; 6). The other object columns (a door's
  angle, a one-hot, a bar's length) are not places: a hand's distance to them means
  nothing.

They are derived, not recorded: an episode of any age gives them, from its
``follower_position`` and ``base_pose`` columns.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from control.robot.description import ARM_SIDES

HAND_POSES = "hand_poses"
HAND_GAP = "hand_gap"
HAND_TO = "hand_to_"
OBJECT_PREFIX = "object_"  # recorded object columns: object_<name> (learning.dataset)
_POSE_SIZE = 9  # position + two rotation columns


PLACE_SUFFIXES = ("_pose", "_position")  # object columns whose first three values are a point


def hand_keys(object_columns: Sequence[str]) -> list[tuple[str, int]]:
    """The derived (name, size) entries of a layout, after its ``object_columns``.
    (Checkpoints made before only places were taken hold ``hand_to_`` entries for other
    columns too; `hand_columns` still derives those, as they were trained.)"""
    keys = [(HAND_POSES, _POSE_SIZE * len(ARM_SIDES)), (HAND_GAP, 3)]
    keys += [(HAND_TO + c[len(OBJECT_PREFIX):], 3 * len(ARM_SIDES)) for c in object_columns
             if c.endswith(PLACE_SUFFIXES)]
    return keys


def is_hand_key(name: str) -> bool:
    return name in (HAND_POSES, HAND_GAP) or name.startswith(HAND_TO)


class HandKinematics:
    """The follower's TCP poses from its joint positions and base pose (Pinocchio)."""

    def __init__(self) -> None:
        from control.robot import models
        from control.robot.dynamics import RobotModel

        robot = models.follower()
        self.model = RobotModel(robot)  # actuated order: arms, grippers, torso, then base
        self.frames = [robot.tcp_frame(s) for s in ARM_SIDES]

    def tcps(self, joint_position: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
        """(n, sides, 3, 4): rotation columns then position, per step and hand."""
        q = np.concatenate([np.atleast_2d(joint_position), np.atleast_2d(base_pose)], axis=1)
        out = np.empty((len(q), len(self.frames), 3, 4))
        for i, row in enumerate(q.astype(np.float64)):
            for k, pose in enumerate(self.model.frame_poses(row, self.frames)):
                out[i, k, :, :3] = pose.rotation
                out[i, k, :, 3] = pose.translation
        return out


def hand_columns(names: Sequence[str], columns: Mapping[str, np.ndarray],
                 kinematics: HandKinematics) -> dict[str, np.ndarray]:
    """The derived columns ``names`` (each (n, size)) from the recorded ``columns``
    (``follower_position``, ``base_pose`` and the ``object_*`` poses, each (n, size))."""
    if not names:
        return {}
    tcp = kinematics.tcps(columns["follower_position"], columns["base_pose"])
    n = len(tcp)
    position = tcp[:, :, :, 3]  # (n, sides, 3)
    out: dict[str, np.ndarray] = {}
    for name in names:
        if name == HAND_POSES:
            rotation = tcp[:, :, :, :2].transpose(0, 1, 3, 2).reshape(n, len(ARM_SIDES), 6)
            out[name] = np.concatenate([position, rotation], axis=2).reshape(n, -1)
        elif name == HAND_GAP:
            out[name] = position[:, 1] - position[:, 0]
        elif name.startswith(HAND_TO):
            column = OBJECT_PREFIX + name[len(HAND_TO):]
            if column not in columns:
                raise ValueError(f"{name} needs the {column!r} column, which is not there")
            target = np.atleast_2d(columns[column])[:, None, :3]
            out[name] = (target - position).reshape(n, -1)
        else:
            raise ValueError(f"{name!r} is not a hand feature")
    return out
