"""`pick`: industrial part picking (paper, "Part Picking").

An aluminium extrusion lies in a marked region on a table; the robot puts it in a bin. Four
task types, as in the paper: long bar with both hands; short bar with the left hand, with the
right hand, or in the middle with both hands. The bin stands at one of three train locations
or, for held-out evaluation, at one of two test locations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import mujoco
import numpy as np
import pinocchio as pin

from control.robot.description import ARM_SIDES, RobotDescription
from control.sim.backend import SimBackend
from control.sim.world import object_box
from control.tasks.base import Observation, Split, Task, body_pose, set_free_body, yaw_of
from control.tasks.motion import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    ArmDriver,
    MotionLimits,
    on_grasp_path,
    step_toward,
    top_down,
    toward_grasp,
    yaw_rotation,
)

TASK_TYPES = ("long_both", "short_left", "short_right", "short_middle")


@dataclass(frozen=True)
class PickConfig:
    table_height: float = 0.75  # m, table top
    table_center: tuple[float, float] = (0.70, 0.0)  # near edge just ahead of the base
    table_half: tuple[float, float] = (0.28, 0.60)
    region_x: tuple[float, float] = (0.46, 0.54)  # marked region for the bar's centre
    region_y: tuple[float, float] = (-0.10, 0.10)
    short_offset_y: float = 0.12  # short bars for one hand lie toward that hand
    yaw_jitter: float = 0.30  # rad around lying across the robot
    long_length: float = 0.50  # m (two hands)
    short_length: float = 0.28  # m
    bar_half_section: float = 0.015  # 30 mm square extrusion
    long_mass: float = 0.8  # kg
    short_mass: float = 0.35
    bin_inner_half: tuple[float, float] = (0.075, 0.31)  # m; long axis across the robot
    bin_wall: float = 0.008
    bin_height: float = 0.06
    # Bin centres; the near wall stays clear of open fingers over the region.
    bin_train: tuple[tuple[float, float], ...] = ((0.725, -0.10), (0.725, 0.0), (0.725, 0.10))
    bin_test: tuple[tuple[float, float], ...] = ((0.725, -0.05), (0.725, 0.05))
    torso_height: float = 0.32  # gantry position for this table
    max_steps: int = 400  # 20 s at 20 Hz


def default_config() -> PickConfig:
    return PickConfig()


@dataclass
class _Episode:
    task_type: str = TASK_TYPES[0]
    bar: str = "long_bar"
    bin_xy: tuple[float, float] = (0.725, 0.0)
    parked: list[str] = field(default_factory=list)


class PickTask(Task):
    name = "pick"
    subtask_names = ("lift", "place")

    def __init__(self, config: PickConfig | None = None, task_type: str | None = None) -> None:
        self.config = config or default_config()
        if task_type is not None and task_type not in TASK_TYPES:
            raise ValueError(f"unknown pick task type {task_type!r}; one of {TASK_TYPES}")
        self.fixed_type = task_type
        self._episode = _Episode()

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    def movable_bodies(self) -> tuple[str, ...]:
        return (self._episode.bar,)

    # -- world --------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        table = spec.worldbody.add_body(name="table", pos=[*c.table_center, c.table_height / 2])
        object_box(table, "table_top", [c.table_half[0], c.table_half[1], c.table_height / 2],
             [0.55, 0.42, 0.30, 1])
        region = spec.worldbody.add_body(name="region", pos=[
            (c.region_x[0] + c.region_x[1]) / 2, 0, c.table_height + 0.0005])
        mark = object_box(region, "region_mark", [(c.region_x[1] - c.region_x[0]) / 2 + 0.04,
                                            c.region_y[1] + c.short_offset_y + 0.16, 0.0005],
                    [0.9, 0.85, 0.2, 1])
        mark.contype = mark.conaffinity = 0
        for name, length, mass, rgba in (("long_bar", c.long_length, c.long_mass,
                                          [0.75, 0.78, 0.82, 1]),
                                         ("short_bar", c.short_length, c.short_mass,
                                          [0.62, 0.70, 0.80, 1])):
            bar = spec.worldbody.add_body(name=name, pos=[0, 0, -1])
            bar.add_freejoint()
            geom = object_box(bar, f"{name}_geom", [length / 2, c.bar_half_section,
                                              c.bar_half_section], rgba)
            geom.mass = mass
            geom.friction = [1.0, 0.01, 0.001]
        bin_body = spec.worldbody.add_body(name="bin", mocap=True,
                                           pos=[*c.bin_train[0], c.table_height])
        ix, iy = c.bin_inner_half
        w, h = c.bin_wall, c.bin_height
        object_box(bin_body, "bin_floor", [ix + w, iy + w, w / 2], [0.2, 0.35, 0.65, 1],
             pos=[0, 0, w / 2])
        for i, (sx, sy, px, py) in enumerate(((w / 2, iy + w, ix + w / 2, 0),
                                              (w / 2, iy + w, -ix - w / 2, 0),
                                              (ix, w / 2, 0, iy + w / 2),
                                              (ix, w / 2, 0, -iy - w / 2))):
            object_box(bin_body, f"bin_wall{i}", [sx, sy, h / 2], [0.2, 0.35, 0.65, 1],
                 pos=[px, py, h / 2])

    def reset(self, sim: SimBackend, rng: np.random.Generator, split: Split) -> dict[str, object]:
        c = self.config
        task_type = self.fixed_type or TASK_TYPES[int(rng.integers(len(TASK_TYPES)))]
        bar = "long_bar" if task_type == "long_both" else "short_bar"
        other = "short_bar" if bar == "long_bar" else "long_bar"
        places = c.bin_train if split == "train" else c.bin_test
        bin_xy = places[int(rng.integers(len(places)))]
        x = rng.uniform(*c.region_x)
        y = rng.uniform(*c.region_y)
        if task_type == "short_left":
            y += c.short_offset_y
        elif task_type == "short_right":
            y -= c.short_offset_y
        yaw = np.pi / 2 + rng.uniform(-c.yaw_jitter, c.yaw_jitter)
        z = c.table_height + c.bar_half_section + 1e-4
        set_free_body(sim, bar, np.array([x, y, z]), yaw)
        set_free_body(sim, other, np.array([-2.0, 3.0, c.bar_half_section]), 0.0)
        sim.data.mocap_pos[sim.model.body("bin").mocapid[0]] = [*bin_xy, c.table_height]
        driver = ArmDriver(sim.robot)
        sim.set_joint_positions(driver.home_positions(c.torso_height))
        self._episode = _Episode(task_type, bar, bin_xy)
        return {"task_type": task_type, "bin": list(bin_xy),
                "bar_pose": [float(x), float(y), float(yaw)]}

    # -- state ----------------------------------------------------------------------------
    def objects(self, sim: SimBackend) -> dict[str, np.ndarray]:
        ep = self._episode
        onehot = np.zeros(len(TASK_TYPES))
        onehot[TASK_TYPES.index(ep.task_type)] = 1.0
        length = self.config.long_length if ep.bar == "long_bar" else self.config.short_length
        return {
            "bar_pose": body_pose(sim, ep.bar),
            "bar_length": np.array([length]),
            "task_type": onehot,
            "bin_position": sim.data.body("bin").xpos.copy(),
        }

    def subtask_status(self, sim: SimBackend) -> tuple[bool, ...]:
        c = self.config
        bar = sim.data.body(self._episode.bar).xpos
        lifted = bar[2] > c.table_height + c.bar_half_section + 0.05
        return lifted, _resting_in_bin(bar, sim.data.body("bin").xpos, c)

    def expert(self, robot: RobotDescription) -> PickExpert:
        return PickExpert(robot, self.config)


def _in_bin(bar: np.ndarray, bin_pos: np.ndarray, c: PickConfig) -> bool:
    rel = bar - bin_pos
    return bool(abs(rel[0]) < c.bin_inner_half[0] and abs(rel[1]) < c.bin_inner_half[1]
                and rel[2] < c.bin_height)


def _resting_in_bin(bar: np.ndarray, bin_pos: np.ndarray, c: PickConfig) -> bool:
    """In the bin and down on its floor: let go, not still held above it."""
    return _in_bin(bar, bin_pos, c) and bar[2] - bin_pos[2] < c.bin_wall + c.bar_half_section * 1.6


def _in_bin_wall(points: np.ndarray, bin_pos: np.ndarray, c: PickConfig) -> np.ndarray:
    """Which of the (…, 2) table points lie over the bin's walls (the ring between the inner
    and the outer outline; the bin stands square to the world)."""
    rel = np.abs(points - bin_pos[:2])
    inner = np.asarray(c.bin_inner_half)
    outer = inner + c.bin_wall
    return np.all(rel <= outer, axis=-1) & ~np.all(rel < inner, axis=-1)


def finger_room(centre: np.ndarray, finger_axis: np.ndarray, along: np.ndarray,
                bin_pos: np.ndarray, c: PickConfig, half_width: float,
                reach: float = GRIPPER_OPEN + 0.03) -> float:
    """Distance (m) from ``centre`` along ±``finger_axis`` to the bin's wall, over a
    finger's footprint ``half_width`` either side of that line along ``along``: how far a
    finger's outer face can open. Fingers reach down past the rim wherever the bar lies
    beside the bin, so this is a footprint test on the table."""
    u = np.array([finger_axis[0], finger_axis[1]])
    u /= np.linalg.norm(u)
    a = np.array([along[0], along[1]])
    a /= max(np.linalg.norm(a), 1e-9)
    step = 0.002
    t = np.arange(0.0, reach, step)
    room = reach
    for sign in (1.0, -1.0):
        for w in (-half_width, 0.0, half_width):
            ray = centre[:2] + w * a + sign * t[:, None] * u
            hit = np.flatnonzero(_in_bin_wall(ray, bin_pos, c))
            if hit.size:
                room = min(room, max(0.0, float(t[hit[0]]) - step))  # the last free sample
    return room


class _GraspPlan(NamedTuple):
    rotation: np.ndarray  # TCP pointing down, fingers square to the bar
    point: np.ndarray  # TCP at the grasp
    opening: float  # finger travel to open to on the way
    room: bool  # the fingers fit beside the bin's wall there


class PickExpert:
    """Grasp points → pre-grasp above → descend → close → lift → carry over the bin →
    lower → release → retreat, chosen afresh from the observation at every step.

    States a policy leaves behind that a grasp planned as for a demonstration could not get
    out of:
    - a bar beside the bin, where opened fingers land on its wall: the fingers open only
      as far as the wall leaves room, the grasp slides along the bar when that is too
      little for the bar's section, and where one hand still has no room, a hand that holds
      drags the bar clear;
    - a bar rolled onto its side: the fingers close square to its length, not along its
      own y axis (which then points up);
    - a bar perched on the bin's wall, "in the bin" but not down on its floor: once it has
      lain still there for ``perched_after`` seconds, it is grasped and placed again. The
      wait (the one thing remembered between steps, and learnt again from any state) keeps
      a bar still falling from a release from being caught again.
    """

    approach_height = 0.10  # pre-grasp above the grasp point (m)
    carry_clearance = 0.10  # bar bottom above the bin rim while carrying (m)
    release_height = 0.035  # bar centre above the bin floor when it is let go (m)
    perched_after = 0.5  # s a bar lies still in the bin, off its floor, before a re-grasp
    wall_margin = 0.006  # between a finger's outer face and the bin's wall (m)
    grasp_slide = 0.01  # step along the bar when looking for room between bar and wall (m)

    def __init__(self, robot: RobotDescription, config: PickConfig) -> None:
        self.config = config
        self.driver = ArmDriver(robot, MotionLimits(speed=0.30))
        gripper = robot.arm.gripper
        assert gripper is not None, "the pick expert drives a robot with grippers"
        self.finger = (gripper.finger_width, gripper.finger_thickness)
        self._still_since: tuple[float, np.ndarray] | None = None  # (time, bar position)
        self.on_path = True  # (tasks.base.Expert)

    def _perched(self, obs: Observation, bar: np.ndarray, bin_pos: np.ndarray) -> bool:
        """In the bin, off its floor, and still for ``perched_after`` s."""
        c = self.config
        if not _in_bin(bar, bin_pos, c) or _resting_in_bin(bar, bin_pos, c):
            self._still_since = None
            return False
        if self._still_since is None or np.linalg.norm(bar - self._still_since[1]) > 0.002:
            self._still_since = (obs.time, bar.copy())
        return obs.time - self._still_since[0] >= self.perched_after

    def _grasp_offsets(self, task_type: str, nominal: float, length: float) -> list[float]:
        """Offsets along the bar to try, nominal first, then toward the bar's middle (the
        two hands keep 12 cm apart) or, for one hand, either way (3 cm from the ends)."""
        steps = np.arange(1, 9) * self.grasp_slide
        if nominal == 0.0:
            limit = length / 2 - 0.03
            out = [0.0]
            for d in steps[steps <= limit]:
                out += [float(d), float(-d)]
            return out
        sign = np.sign(nominal)
        return [nominal] + [float(nominal - sign * d) for d in steps if abs(nominal) - d >= 0.06]

    def _grasp_plan(self, bar_pose: pin.SE3, offsets: list[float], finger_axis: np.ndarray,
                    bin_pos: np.ndarray) -> tuple[float, float, bool]:
        """(offset along the bar, finger opening, room): the first offset whose fingers can
        open ``wall_margin`` clear of the bin's wall with room for the bar's section to
        spare; else, with ``room`` False, the one with the most room (the nearest to nominal
        of those within a millimetre of it, so the choice does not flicker)."""
        c = self.config
        half = c.bar_half_section
        axis = bar_pose.rotation[:, 0]
        rim = bin_pos[2] + c.bin_height
        tried: list[tuple[float, float]] = []
        for o in offsets:
            point = bar_pose.translation + o * axis
            if point[2] - half - self.wall_margin > rim:
                return o, GRIPPER_OPEN, True  # fingertips stay above the walls
            width, thickness = self.finger
            room = (finger_room(point, finger_axis, axis, bin_pos, c, width / 2)
                    - thickness - self.wall_margin)
            opening = min(GRIPPER_OPEN, room)
            if opening >= half + 0.008:
                return o, opening, True
            tried.append((o, opening))
        most = max(opening for _, opening in tried)
        o, opening = next(t for t in tried if t[1] >= most - 0.001)
        return o, max(opening, half + 0.004), False

    def _hands(self, task_type: str, length: float) -> dict[str, float]:
        """Hand → grasp offset along the bar (its local x)."""
        if task_type == "short_left":
            return {"left": 0.0}
        if task_type == "short_right":
            return {"right": 0.0}
        offset = 0.17 if task_type == "long_both" else 0.085
        return {"left": offset, "right": -offset}

    def act(self, obs: Observation) -> np.ndarray:
        c = self.config
        d = self.driver
        bar = obs.objects["bar_pose"]
        task_type = TASK_TYPES[int(np.argmax(obs.objects["task_type"]))]
        bin_pos = obs.objects["bin_position"]
        bar_rot = pin.Quaternion(bar[3], bar[4], bar[5], bar[6]).toRotationMatrix()
        bar_pose = pin.SE3(bar_rot, bar[:3].copy())
        hands = self._hands(task_type, float(obs.objects["bar_length"][0]))
        # Grasp the end that lies on each hand's side.
        axis = bar_rot[:, 0]
        if axis[1] < 0:
            hands = {s: -o for s, o in hands.items()}
        tcp = {s: d.tcp(obs, s) for s in ARM_SIDES}
        # Fingers close level and square to the bar's length, whichever face is up (a bar
        # rolled onto its side has its own y axis pointing up).
        across = np.cross([0.0, 0.0, 1.0], axis)
        if np.linalg.norm(across) < 0.2:  # standing on end: its y axis is level
            across = bar_rot[:, 1]
        half = c.bar_half_section
        length = float(obs.objects["bar_length"][0])
        # Held: closed on the bar's section with the TCP on its centre line (wherever along
        # it the grasp slid to).
        held = {s: (half - 0.008 < d.gripper(obs, s) < half + 0.004
                    and _off_centre_line(tcp[s].translation, bar_pose, length) < 0.03)
                for s in hands}
        goals: dict[str, pin.SE3 | None] = {s: None for s in ARM_SIDES}
        grippers = {s: GRIPPER_OPEN for s in ARM_SIDES}
        perched = self._perched(obs, bar[:3], bin_pos)

        self.on_path = True  # placed, or carrying: where demonstrations go
        if _in_bin(bar[:3], bin_pos, c) and not perched:
            for s in hands:
                grippers[s] = GRIPPER_OPEN
                if d.gripper(obs, s) > half + 0.01:  # released: lift clear, then rest
                    up = tcp[s].translation.copy()
                    up[2] = bin_pos[2] + c.bin_height + 0.15
                    low = tcp[s].translation[2] < up[2] - 0.02
                    goals[s] = pin.SE3(tcp[s].rotation, up) if low else None
                else:
                    goals[s] = tcp[s]
            return d.act(obs, goals, grippers, torso=c.torso_height)

        if all(held.values()):
            for s in hands:
                grippers[s] = GRIPPER_CLOSED
            carry_z = bin_pos[2] + c.bin_height + self.carry_clearance + half
            yaw = yaw_of(bar[3:])
            # Lie along the bin's long axis (world y): the bar yaw nearest to ±pi/2.
            goal_yaw = np.pi / 2 if np.cos(yaw - np.pi / 2) >= 0 else -np.pi / 2
            # Anywhere along the bin's long axis will do: the nearest spot saves reach.
            slack = max(0.0, c.bin_inner_half[1] - length / 2 - 0.03)
            drop_xy = np.array([bin_pos[0], np.clip(bar[1], bin_pos[1] - slack,
                                                    bin_pos[1] + slack)])
            xy_err = np.linalg.norm(bar[:2] - drop_xy)
            # 2.5 cm: the bin leaves the bar 6 cm each way across and 3 cm at its ends, and
            # an arm at the edge of its reach (one hand, the far end of the bin) holds the
            # bar no closer through the leader than 1.5-2.5 cm, where 1.5 cm left it
            # hovering until the time ran out.
            aligned = xy_err < 0.025 and abs(np.sin(yaw - goal_yaw)) < 0.12
            if aligned and bar[2] < bin_pos[2] + self.release_height + 0.01:
                for s in hands:
                    grippers[s] = GRIPPER_OPEN
                bar_goal = bar_pose
            elif aligned:
                bar_goal = pin.SE3(yaw_rotation(goal_yaw) @ _tilt(bar_rot),
                                   np.array([*drop_xy, bin_pos[2] + self.release_height]))
            elif bar[2] < carry_z - 0.03:
                bar_goal = pin.SE3(bar_rot, np.array([*bar[:2], carry_z]))
            else:
                bar_goal = pin.SE3(yaw_rotation(goal_yaw) @ _tilt(bar_rot),
                                   np.array([*drop_xy, carry_z]))
            # Move the bar one bounded step, and each hand rigidly with it.
            bar_next = step_toward(bar_pose, bar_goal, d.limits)
            for s in hands:
                rel = bar_pose.actInv(tcp[s])
                goals[s] = bar_next.act(rel)
            return d.act(obs, goals, grippers, torso=c.torso_height,
                         hand_limits=MotionLimits(speed=1.0, turn_rate=3.0))

        # TCP a little above the bar's centre line, so the fingertips clear the table.
        lift = np.array([0.0, 0.0, 0.004])
        plans: dict[str, _GraspPlan] = {}
        for s, nominal in hands.items():
            rot = top_down(across, d.home_rotation(s))
            offset, open_to, room = self._grasp_plan(
                bar_pose, self._grasp_offsets(task_type, nominal, length), rot[:, 1], bin_pos)
            plans[s] = _GraspPlan(rot, bar_pose.translation + offset * axis + lift, open_to,
                                  room)
        # A hand with no room beside the bin's wall waits above while the hands that hold
        # drag the bar clear of the wall, low over the table.
        cramped = [s for s in hands if not plans[s].room and not held[s]]
        # Dragging the bar off the bin's wall is recovering; else each hand holds or is on
        # its grasp's path.
        self.on_path = not cramped and all(
            held[s] or on_grasp_path(tcp[s], plans[s].rotation, plans[s].point,
                                     d.gripper(obs, s), half, self.approach_height)
            for s in hands)
        drag_to = None
        if cramped and any(held.values()) and not _in_bin(bar[:3], bin_pos, c):
            away = _away_from_bin(plans[cramped[0]].point, bin_pos, c)
            drag_to = step_toward(bar_pose, pin.SE3(bar_rot, np.array(
                [*(bar[:2] + 0.05 * away), c.table_height + half + 0.01])), d.limits)
        for s in hands:
            rot, g, open_to, _ = plans[s]
            opening = d.gripper(obs, s)
            if held[s]:
                # Hold still until the other hand has its grasp too (or drag the bar clear).
                grippers[s] = GRIPPER_CLOSED
                goals[s] = tcp[s] if drag_to is None else drag_to.act(bar_pose.actInv(tcp[s]))
            elif drag_to is not None and s in cramped and opening >= half - 0.008:
                # Wait above while the other hand drags the bar clear of the bin's wall.
                pre = g + np.array([0, 0, self.approach_height])
                here = tcp[s].translation
                grippers[s] = open_to
                goals[s] = pin.SE3(rot, np.array([*here[:2], pre[2]]) if here[2] < pre[2] - 0.03
                                   else pre)
            else:
                goals[s], grippers[s] = toward_grasp(tcp[s], rot, g, opening, half,
                                                     self.approach_height, open_to)
        return d.act(obs, goals, grippers, torso=c.torso_height)


def _away_from_bin(point: np.ndarray, bin_pos: np.ndarray, c: PickConfig) -> np.ndarray:
    """Unit table direction from the bin's wall nearest ``point`` (outside the bin) out."""
    rel = point[:2] - bin_pos[:2]
    beyond = np.abs(rel) - (np.asarray(c.bin_inner_half) + c.bin_wall)
    k = int(np.argmax(beyond))
    out = np.zeros(2)
    out[k] = 1.0 if rel[k] >= 0 else -1.0
    return out


def _off_centre_line(point: np.ndarray, bar_pose: pin.SE3, length: float) -> float:
    """Distance (m) from ``point`` to the bar's centre line, between its ends."""
    axis = bar_pose.rotation[:, 0]
    rel = point - bar_pose.translation
    along = float(np.clip(rel @ axis, -length / 2, length / 2))
    return float(np.linalg.norm(rel - along * axis))


def _tilt(rot: np.ndarray) -> np.ndarray:
    """The part of a rotation that is not about z (keep the bar's roll/pitch while turning)."""
    yaw = np.arctan2(rot[1, 0], rot[0, 0])
    return yaw_rotation(-yaw) @ rot
