"""Building blocks of the scripted experts: hand poses from an observation, bounded
Cartesian steps toward a goal, and IK from the measured joints to an action.

An expert picks goals from the current observation every step; these helpers turn goals into
one small, feasible step, so an expert never depends on where it was a step ago.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from control.robot.description import ARM_SIDES, RobotDescription
from control.robot.dynamics import RobotModel
from control.robot.ik import ArmIk
from control.tasks.base import ActionLayout, Observation

GRIPPER_OPEN = 0.040  # finger travel (m) commanded to open
GRIPPER_CLOSED = 0.0  # commanded to close: the force limit sets the squeeze


@dataclass(frozen=True)
class MotionLimits:
    speed: float = 0.30  # m/s of a hand (or carried object) toward its goal
    turn_rate: float = 1.5  # rad/s
    dt: float = 0.05  # control period (s)


def top_down(finger_axis: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Rotation of a TCP pointing straight down with its fingers closing along
    ``finger_axis`` (horizontal). Of the two such rotations, the one nearer ``reference``.
    A vertical ``finger_axis`` has no level direction to close along (the y axis of a bar
    rolled onto its side: it made the pick expert's action NaN); the fingers then keep the
    reference's level direction, or world y."""
    y = np.array([finger_axis[0], finger_axis[1], 0.0])
    if np.linalg.norm(y) < 1e-9 and reference is not None:
        y = np.array([reference[0, 1], reference[1, 1], 0.0])
    if np.linalg.norm(y) < 1e-9:
        y = np.array([0.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, 1.0])  # the gripper points along its -z
    candidates = [np.column_stack([np.cross(s * y, z), s * y, z]) for s in (1.0, -1.0)]
    if reference is None:
        return candidates[0]
    return min(candidates, key=lambda r: np.linalg.norm(pin.log3(r.T @ reference)))


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# How near the approach point above a grasp, and how nearly turned to it, a hand is where a
# demonstration's passes (m, rad): the expert's own tolerances for going down onto it.
AT_APPROACH = (0.015, 0.15)


def on_grasp_path(tcp: pin.SE3, rot: np.ndarray, point: np.ndarray, opening: float,
                  half_section: float, approach_height: float) -> bool:
    """Whether a hand on its way to a top-down grasp (as `toward_grasp` drives it) is where a
    demonstration's passes: open, and at the approach point above the grasp or over the
    grasp on the way down, turned to it. Backing off a grasp closed on nothing, rising
    before going across, or heading for the approach point from elsewhere is recovering."""
    turned = np.linalg.norm(pin.log3(rot.T @ tcp.rotation))
    if opening < half_section - 0.008 or turned >= AT_APPROACH[1]:
        return False
    here = tcp.translation
    pre = point + np.array([0, 0, approach_height])
    return bool(np.linalg.norm(here[:2] - point[:2]) < 0.012
                or np.linalg.norm(here - pre) < AT_APPROACH[0])


def toward_grasp(tcp: pin.SE3, rot: np.ndarray, point: np.ndarray, opening: float,
                 half_section: float, approach_height: float, open_to: float = GRIPPER_OPEN
                 ) -> tuple[pin.SE3, float]:
    """One hand that holds nothing yet, on its way to a top-down grasp (``rot``, TCP at
    ``point``) of a bar of ``half_section``: its next goal and gripper command.

    Closed on nothing: open and back off upward. Over the grasp and turned to it: down
    onto it, closing once there. Low and away from it: up before across. Else: to the
    approach point ``approach_height`` above it, open (to ``open_to``)."""
    pre = point + np.array([0, 0, approach_height])
    here = tcp.translation
    xy_off = np.linalg.norm(here[:2] - point[:2])
    turned = np.linalg.norm(pin.log3(rot.T @ tcp.rotation))
    if opening < half_section - 0.008:
        return pin.SE3(rot, np.array([*here[:2], max(here[2], pre[2])])), open_to
    if xy_off < 0.012 and turned < 0.15:
        near = np.linalg.norm(here - point) < 0.012
        return pin.SE3(rot, point), GRIPPER_CLOSED if near else open_to
    if here[2] < pre[2] - 0.03 and xy_off > 0.03:
        return pin.SE3(rot, np.array([*here[:2], pre[2]])), open_to
    return pin.SE3(rot, pre), open_to


def step_toward(current: pin.SE3, goal: pin.SE3, limits: MotionLimits) -> pin.SE3:
    """The pose one control period along the way from ``current`` to ``goal``."""
    delta = goal.translation - current.translation
    dist = np.linalg.norm(delta)
    max_dist = limits.speed * limits.dt
    if dist > max_dist:
        delta *= max_dist / dist
    rot = pin.log3(goal.rotation @ current.rotation.T)
    angle = np.linalg.norm(rot)
    max_angle = limits.turn_rate * limits.dt
    if angle > max_angle:
        rot *= max_angle / angle
    return pin.SE3(pin.exp3(rot) @ current.rotation, current.translation + delta)


class ArmDriver:
    """Turns per-hand TCP goals into an action, re-solving IK from the measured joints."""

    def __init__(self, robot: RobotDescription, limits: MotionLimits | None = None) -> None:
        self.robot = robot
        self.layout = ActionLayout.for_robot(robot)
        self.model = RobotModel(robot, self.layout.joint_names)
        self.ik = {side: ArmIk(self.model, side) for side in ARM_SIDES}
        self.limits = limits or MotionLimits()
        self.rest = self.home_posture()

    def set_base(self, obs: Observation) -> None:
        names = [b.name for b in self.robot.base or ()]
        self.model.set_fixed(dict(zip(names, obs.base_pose, strict=True)))

    def tcp(self, obs: Observation, side: str) -> pin.SE3:
        self.set_base(obs)
        return self.model.frame_pose(obs.joint_position, self.robot.tcp_frame(side))

    def gripper(self, obs: Observation, side: str) -> float:
        return float(obs.joint_position[self.layout.index(self.robot.gripper_joint_name(side))])

    # A hand-down pose in front of the torso, found by searching IK solutions for the one
    # farthest from the joint limits that still reaches the whole table (left arm; the right
    # arm mirrors it: roll and rotate joints change sign).
    HOME_LEFT = (-1.066, 1.114, -0.588, -1.868, 2.130, -0.759, 1.601)
    MIRROR = (1.0, -1.0, -1.0, 1.0, -1.0, -1.0, 1.0)

    def home_rotation(self, side: str) -> np.ndarray:
        """TCP rotation at home: pointing down, fingers closing fore and aft."""
        rot = top_down(np.array([1.0, 0.0, 0.0]), np.eye(3))
        if side == "right":
            mirror = np.diag([1.0, -1.0, 1.0])
            rot = mirror @ rot @ mirror
        return rot

    def home_posture(self) -> dict[str, np.ndarray]:
        """Arm joints with both hands in front of the torso, pointing down: the rest pose the
        IK null space pulls toward, and the pose episodes start from."""
        names = self.layout.joint_names
        q = np.zeros(len(names))
        q[names.index("torso_lift")] = 0.32
        out: dict[str, np.ndarray] = {}
        for side, sign in (("left", 1.0), ("right", -1.0)):
            ik = self.ik[side]
            q[ik.indices] = np.array(self.HOME_LEFT) * (1 if side == "left" else
                                                        np.array(self.MIRROR))
            target = pin.SE3(self.home_rotation(side), np.array([0.50, 0.20 * sign, 0.95]))
            for _ in range(5):
                q, _err = ik.solve(q, target)
            out[side] = q[ik.indices].copy()
        return out

    def home_positions(self, torso: float) -> dict[str, float]:
        """Joint positions for a reset: home arms, grippers open, torso at ``torso`` (m)."""
        names = self.layout.joint_names
        q: dict[str, float] = {}
        for side in ARM_SIDES:
            for i, value in zip(self.ik[side].indices, self.rest[side], strict=True):
                q[names[i]] = float(value)
            q[self.robot.gripper_joint_name(side)] = GRIPPER_OPEN
        q["torso_lift"] = torso
        return q

    def act(self, obs: Observation, goals: dict[str, pin.SE3 | None],
            grippers: dict[str, float], torso: float | None = None,
            base: tuple[float, float, float] = (0.0, 0.0, 0.0),
            hand_limits: MotionLimits | None = None) -> np.ndarray:
        """Action moving each hand one bounded step toward its goal (None: back to rest)."""
        self.set_base(obs)
        names = self.layout.joint_names
        q = obs.joint_position.copy()
        if torso is not None:
            q[names.index("torso_lift")] = torso
        limits = hand_limits or self.limits
        target = q.copy()
        for side in ARM_SIDES:
            goal = goals.get(side)
            ik = self.ik[side]
            if goal is None:
                # Back to rest, at a bounded joint speed.
                now = q[ik.indices]
                delta = np.clip(self.rest[side] - now, -0.8 * limits.dt, 0.8 * limits.dt)
                target[ik.indices] = now + delta
                continue
            current = self.model.frame_pose(q, ik.frame)
            waypoint = step_toward(current, goal, limits)
            solved, _err = ik.solve(q, waypoint, rest=self.rest[side])
            target[ik.indices] = solved[ik.indices]
        for side, opening in grippers.items():
            target[names.index(self.robot.gripper_joint_name(side))] = opening
        return np.concatenate([target, np.asarray(base, float)])
