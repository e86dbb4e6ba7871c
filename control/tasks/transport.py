"""`transport`: part transport (paper, "Part Transport").

A long aluminium extrusion lies on the floor in front of the robot. The robot lowers its
torso, grasps the beam with both hands, lifts it, drives the base to a tote standing 1.2–2.5 m
away and drops the beam in. The tote's direction from the start comes from one of six train
sectors or, for held-out evaluation, from one of the six sectors between them, so the base
has to turn as well as drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from control.robot.description import ARM_SIDES, RobotDescription
from control.sim.backend import SimBackend
from control.sim.world import ROBOT_CONTYPE, object_box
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


@dataclass(frozen=True)
class TransportConfig:
    beam_length: float = 0.60  # m: too long to balance in one hand
    beam_half_section: float = 0.015  # 30 mm square extrusion
    beam_mass: float = 1.0  # kg: heavy profile, still well inside two arms' 1.5 kg payload
    # Beam centre ahead of the base: with the grasp offsets and the yaw jitter both grasp
    # points stay inside the hands' floor reach (x 0.45–0.65 m, |y| < 0.25 m, torso down).
    beam_x: tuple[float, float] = (0.52, 0.58)
    beam_y: tuple[float, float] = (-0.05, 0.05)
    beam_yaw_jitter: float = 0.25  # rad about lying across the robot
    tote_inner_half: tuple[float, float] = (0.12, 0.36)  # m; the long axis (local y) takes
    # the 0.6 m beam with 6 cm to spare at each end
    tote_wall: float = 0.01
    tote_height: float = 0.18  # floor-standing tote: the beam must be carried over its rim
    tote_distance: tuple[float, float] = (1.2, 2.5)  # m from the start: the base must drive
    # Directions (deg) of the tote from the start, one sector each, sectors sector_half wide
    # either side: train and test alternate around the circle with 6° gaps between them, so
    # test placements are new directions, not new samples of the train ones.
    train_directions: tuple[float, ...] = (0.0, 60.0, 120.0, 180.0, -120.0, -60.0)
    test_directions: tuple[float, ...] = (30.0, 90.0, 150.0, -150.0, -90.0, -30.0)
    sector_half: float = 12.0  # deg
    tote_yaw_jitter: float = 0.30  # rad: the tote's long side is only roughly toward the start
    torso_start: float = 0.20  # m: the episode starts standing; lowering is part of the task
    torso_grasp: float = -0.20  # bottom of the gantry: the hands reach the floor
    torso_carry: float = 0.05  # raised with the beam, so the arms keep their grasp posture
    max_steps: int = 600  # 30 s at 20 Hz: a clean run takes 8 s, one re-grasp about 18 s


def default_config() -> TransportConfig:
    return TransportConfig()


class TransportTask(Task):
    name = "transport"
    subtask_names = ("lift", "reach_tote", "drop")
    # Mid-task for the expert: the grasp closes near step 35, the drive ends near step 130.
    perturb_window = (20, 140)

    def __init__(self, config: TransportConfig | None = None) -> None:
        self.config = config or default_config()

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    def movable_bodies(self) -> tuple[str, ...]:
        return ("beam",)

    # -- world --------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        beam = spec.worldbody.add_body(name="beam", pos=[0, 0, -1])
        beam.add_freejoint()
        geom = object_box(beam, "beam_geom", [c.beam_length / 2, c.beam_half_section,
                                        c.beam_half_section], [0.75, 0.78, 0.82, 1])
        geom.mass = c.beam_mass
        geom.friction = [1.0, 0.01, 0.001]
        # Mocap: the robot cannot shove the tote while it docks against it.
        tote = spec.worldbody.add_body(name="tote", mocap=True, pos=[2.0, 0, 0])
        ix, iy = c.tote_inner_half
        w, h = c.tote_wall, c.tote_height
        rgba = [0.85, 0.45, 0.15, 1]
        object_box(tote, "tote_floor", [ix + w, iy + w, w / 2], rgba, pos=[0, 0, w / 2])
        for i, (sx, sy, px, py) in enumerate(((w / 2, iy + w, ix + w / 2, 0),
                                              (w / 2, iy + w, -ix - w / 2, 0),
                                              (ix, w / 2, 0, iy + w / 2),
                                              (ix, w / 2, 0, -iy - w / 2))):
            object_box(tote, f"tote_wall{i}", [sx, sy, h / 2], rgba, pos=[px, py, h / 2])

    def reset(self, sim: SimBackend, rng: np.random.Generator, split: Split) -> dict[str, object]:
        c = self.config
        directions = c.train_directions if split == "train" else c.test_directions
        centre = directions[int(rng.integers(len(directions)))]
        direction = math.radians(centre + rng.uniform(-c.sector_half, c.sector_half))
        distance = rng.uniform(*c.tote_distance)
        tote_xy = distance * np.array([math.cos(direction), math.sin(direction)])
        tote_yaw = direction + rng.uniform(-c.tote_yaw_jitter, c.tote_yaw_jitter)
        tote = sim.model.body("tote").mocapid[0]
        sim.data.mocap_pos[tote] = [*tote_xy, 0.0]
        sim.data.mocap_quat[tote] = [math.cos(tote_yaw / 2), 0, 0, math.sin(tote_yaw / 2)]
        x = rng.uniform(*c.beam_x)
        y = rng.uniform(*c.beam_y)
        yaw = np.pi / 2 + rng.uniform(-c.beam_yaw_jitter, c.beam_yaw_jitter)
        set_free_body(sim, "beam", np.array([x, y, c.beam_half_section + 1e-4]), yaw)
        sim.set_joint_positions(ArmDriver(sim.robot).home_positions(c.torso_start))
        return {"tote_pose": [float(tote_xy[0]), float(tote_xy[1]), float(tote_yaw)],
                "tote_direction_deg": math.degrees(direction),
                "beam_pose": [float(x), float(y), float(yaw)]}

    # -- state ----------------------------------------------------------------------------
    def objects(self, sim: SimBackend) -> dict[str, np.ndarray]:
        return {"beam_pose": body_pose(sim, "beam"), "tote_pose": body_pose(sim, "tote")}

    def subtask_status(self, sim: SimBackend) -> tuple[bool, ...]:
        c = self.config
        beam = sim.data.body("beam").xpos
        tote = body_pose(sim, "tote")
        lifted = bool(beam[2] > c.beam_half_section + 0.10)
        over = _over_tote(beam, tote, c)
        on_floor = beam[2] - tote[2] < c.tote_wall + c.beam_half_section * 1.6
        return lifted, over, over and on_floor and not _touching_robot(sim, "beam")

    def expert(self, robot: RobotDescription) -> TransportExpert:
        return TransportExpert(robot, self.config)


def _over_tote(point: np.ndarray, tote: np.ndarray, c: TransportConfig) -> bool:
    """Whether ``point`` lies above the tote's inner floor (at any height)."""
    rel = yaw_rotation(yaw_of(tote[3:])).T @ (point - tote[:3])
    return bool(abs(rel[0]) < c.tote_inner_half[0] and abs(rel[1]) < c.tote_inner_half[1])


def _touching_robot(sim: SimBackend, body: str) -> bool:
    """Whether any robot geom touches ``body``: dropped means let go, not pressed down."""
    m, d = sim.model, sim.data
    target = m.body(body).id
    for contact in d.contact[:d.ncon]:
        for mine, other in ((contact.geom1, contact.geom2), (contact.geom2, contact.geom1)):
            if m.geom_bodyid[mine] == target and m.geom_contype[other] == ROBOT_CONTYPE:
                return True
    return False


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _heading(rot: np.ndarray) -> float:
    """Yaw of a rotation's x axis (the beam's length) in the horizontal plane."""
    return math.atan2(rot[1, 0], rot[0, 0])


def _axis_onto(rot: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``rot`` turned the least that lays its x axis (the beam's length) along ±``direction``:
    whatever the beam's roll about its own axis, the hands keep it."""
    axis = rot[:, 0]
    goal = direction / np.linalg.norm(direction)
    if axis @ goal < 0:
        goal = -goal
    cross = np.cross(axis, goal)
    sin = float(np.linalg.norm(cross))
    if sin < 1e-9:
        return rot
    return pin.exp3(cross / sin * math.atan2(sin, float(axis @ goal))) @ rot


class TransportExpert:
    """Nothing held: drive so the beam lies across the robot within reach, lower the torso,
    pre-grasp above both grasp points, descend, close. Held: lift the beam to a carry pose
    fixed to the base while raising the torso, drive to the pose facing the tote, align the
    beam over it with the arms, lower, release; then lift the hands clear. Chosen afresh from
    the observation at every step."""

    approach_height = 0.10  # pre-grasp above the grasp point (m)
    grasp_offset = 0.18  # hands from the beam centre along it (m): wide, inside ±0.25 reach
    reach_x = (0.51, 0.59)  # beam centre ahead of the base where both hands can grasp (m)
    reach_y = 0.06  # and across (m)
    reach_yaw = 0.30  # rad the beam may lie off across-the-robot
    standoff = 0.90  # beam ahead of the base centre before driving in to grasp it (m)
    tote_clearance = 0.85  # tote centre from the base centre for the base to turn freely (m):
    # the base's half diagonal 0.45 m plus the tote's half length 0.37 m
    carry_ahead = 0.56  # beam centre (and the tote at the drop) ahead of the base centre (m):
    # the tote's near wall then stays 6 cm clear of the base's front edge at 0.37 m
    carry_clearance = 0.08  # beam bottom above the tote rim while carrying (m)
    release_clearance = 0.03  # beam bottom above the rim when it is let go (m)
    dock_tolerance = (0.03, 0.05)  # base at the drop pose: m, rad
    drive_speed = 0.5  # m/s: a brisk walk, a third of the base's 1.5 m/s
    turn_rate = 0.8  # rad/s: the beam's ends then sweep at under 0.5 m/s
    drive_gain = (1.2, 2.0)  # P gains on the base pose error: 1/s for m, 1/s for rad
    base_accel = (1.5, 3.0)  # m/s², rad/s²: the command stays this near the measured velocity
    torso_speed = 0.20  # m/s, inside the gantry's 0.25 m/s

    def __init__(self, robot: RobotDescription, config: TransportConfig) -> None:
        self.config = config
        self.driver = ArmDriver(robot, MotionLimits(speed=0.30))
        self.torso_index = self.driver.layout.index("torso_lift")
        # Hands while the base moves them: the base's own speed plus the beam's.
        self.carry_limits = MotionLimits(speed=2.0, turn_rate=4.0)
        self.on_path = True  # (tasks.base.Expert)

    def act(self, obs: Observation) -> np.ndarray:
        c = self.config
        d = self.driver
        x, y, yaw = obs.base_pose
        base = pin.SE3(yaw_rotation(yaw), np.array([x, y, 0.0]))
        beam = obs.objects["beam_pose"]
        tote = obs.objects["tote_pose"]
        beam_rot = pin.Quaternion(beam[3], beam[4], beam[5], beam[6]).toRotationMatrix()
        beam_pose = pin.SE3(beam_rot, beam[:3].copy())
        # Each hand takes the end on its own side of the robot.
        axis = beam_rot[:, 0]
        if axis @ base.rotation[:, 1] < 0:
            axis = -axis
        offsets = {"left": self.grasp_offset, "right": -self.grasp_offset}
        tcp = {s: d.tcp(obs, s) for s in ARM_SIDES}
        half = c.beam_half_section
        held = {s: self._holds(obs, tcp[s], beam_pose, axis, offsets[s]) for s in ARM_SIDES}
        rim = tote[2] + c.tote_height
        self.on_path = True  # releasing or carrying: where demonstrations go
        if _over_tote(beam[:3], tote, c) and beam[2] - half < rim + self.release_clearance + 0.01:
            return self._release(obs, tcp)
        if all(held.values()):
            return self._carry(obs, base, beam_pose, tote, tcp)
        rel = base.actInv(beam_pose)
        across_yaw = _wrap(_heading(rel.rotation) - np.pi / 2)
        reachable = (self.reach_x[0] < rel.translation[0] < self.reach_x[1]
                     and abs(rel.translation[1]) < self.reach_y
                     and abs(math.sin(across_yaw)) < math.sin(self.reach_yaw))
        if reachable or any(held.values()):
            return self._grasp(obs, base, beam_pose, axis, offsets, tcp, held)
        return self._approach(obs, base, beam_pose, tote)

    # -- phases ---------------------------------------------------------------------------
    def _holds(self, obs: Observation, tcp: pin.SE3, beam: pin.SE3, axis: np.ndarray,
               offset: float) -> bool:
        """Gripper closed on the beam's section, TCP on the beam on this hand's half."""
        c = self.config
        half = c.beam_half_section
        side = "left" if offset > 0 else "right"
        opening = self.driver.gripper(obs, side)
        local = tcp.translation - beam.translation
        along = float(local @ axis) * np.sign(offset)
        off_axis = np.linalg.norm(local - (local @ axis) * axis)
        return bool(half - 0.008 < opening < half + 0.004 and off_axis < 0.025
                    and 0.05 < along < c.beam_length / 2 - 0.02)

    def _torso(self, obs: Observation, goal: float) -> float:
        """One bounded step of the gantry toward ``goal`` from where it is."""
        now = float(obs.joint_position[self.torso_index])
        step = self.torso_speed * self.driver.limits.dt
        return now + float(np.clip(goal - now, -step, step))

    def _drive(self, obs: Observation, goal: np.ndarray | None) -> tuple[float, float, float]:
        """Base velocity command toward ``goal`` (x, y, yaw in the world; None: stop): a P
        controller in the base frame, capped in speed and in change from the measured
        velocity, so a carried beam is never jerked."""
        x, y, yaw = obs.base_pose
        want = np.zeros(3)
        if goal is not None:
            err = yaw_rotation(yaw).T @ np.array([goal[0] - x, goal[1] - y, 0.0])
            want[:2] = self.drive_gain[0] * err[:2]
            speed = float(np.linalg.norm(want[:2]))
            if speed > self.drive_speed:
                want[:2] *= self.drive_speed / speed
            want[2] = np.clip(self.drive_gain[1] * _wrap(goal[2] - yaw), -self.turn_rate,
                              self.turn_rate)
        dt = self.driver.limits.dt
        accel = np.array([self.base_accel[0], self.base_accel[0], self.base_accel[1]]) * dt
        cmd = np.clip(want, obs.base_velocity - accel, obs.base_velocity + accel)
        return float(cmd[0]), float(cmd[1]), float(cmd[2])

    def _dock_pose(self, obs: Observation, tote: np.ndarray) -> np.ndarray:
        """Base pose facing the tote across its long side, the side nearer the base."""
        tote_yaw = yaw_of(tote[3:])
        best = np.zeros(3)
        best_dist = np.inf
        for facing in (tote_yaw, tote_yaw + np.pi):
            xy = tote[:2] - self.carry_ahead * np.array([math.cos(facing), math.sin(facing)])
            dist = float(np.linalg.norm(xy - obs.base_pose[:2]))
            if dist < best_dist:
                best, best_dist = np.array([*xy, _wrap(facing)]), dist
        return best

    def _approach(self, obs: Observation, base: pin.SE3, beam: pin.SE3,
                  tote: np.ndarray) -> np.ndarray:
        """Hands at rest and open, drive until the beam lies across the robot in reach:
        first to a stand-off on the robot's side of the beam, then straight in, so the base
        never runs over it. Docked at the tote, back straight off it first: turning there
        would sweep the base's corners into it."""
        c = self.config
        beam_yaw = _heading(beam.rotation)
        offset = obs.base_pose[:2] - beam.translation[:2]
        facing = min((beam_yaw - np.pi / 2, beam_yaw + np.pi / 2),
                     key=lambda f: float(offset @ [math.cos(f), math.sin(f)]))
        rel = base.actInv(beam)
        across_yaw = _wrap(_heading(rel.rotation) - np.pi / 2)
        lined_up = (self.reach_x[0] < rel.translation[0] < self.standoff + 0.05
                    and abs(rel.translation[1]) < 0.08
                    and abs(math.sin(across_yaw)) < math.sin(self.reach_yaw))
        # Lined up across the beam is where a demonstration's approach drives in from.
        self.on_path = lined_up
        ahead = sum(self.reach_x) / 2 if lined_up else self.standoff
        xy = beam.translation[:2] - ahead * np.array([math.cos(facing), math.sin(facing)])
        goal = np.array([*xy, _wrap(facing)])
        away = obs.base_pose[:2] - tote[:2]
        if np.linalg.norm(away) < self.tote_clearance:
            goal = np.array([*(obs.base_pose[:2] + 0.3 * away / np.linalg.norm(away)),
                             obs.base_pose[2]])
        grippers = {s: GRIPPER_OPEN for s in ARM_SIDES}
        return self.driver.act(obs, {s: None for s in ARM_SIDES}, grippers,
                               torso=self._torso(obs, c.torso_grasp),
                               base=self._drive(obs, goal))

    def _grasp(self, obs: Observation, base: pin.SE3, beam: pin.SE3, axis: np.ndarray,
               offsets: dict[str, float], tcp: dict[str, pin.SE3],
               held: dict[str, bool]) -> np.ndarray:
        c = self.config
        d = self.driver
        half = c.beam_half_section
        across = np.cross([0.0, 0.0, 1.0], axis)
        # TCP a little above the beam's centre line, so the fingertips stay off the floor.
        lift = np.array([0.0, 0.0, 0.004])
        goals: dict[str, pin.SE3 | None] = {}
        grippers = {}
        for s in ARM_SIDES:
            g = beam.translation + offsets[s] * axis + lift
            # Of the two top-down grasps, the one nearer the hand's home pose as the base
            # stands now (home_rotation is for a base at yaw 0).
            rot = top_down(across, base.rotation @ d.home_rotation(s))
            self.on_path = self.on_path and (held[s] or on_grasp_path(
                tcp[s], rot, g, d.gripper(obs, s), half, self.approach_height))
            if held[s]:
                # Hold still until the other hand has its grasp too.
                grippers[s] = GRIPPER_CLOSED
                goals[s] = tcp[s]
            else:
                goals[s], grippers[s] = toward_grasp(tcp[s], rot, g, d.gripper(obs, s), half,
                                                     self.approach_height)
        return d.act(obs, goals, grippers, torso=self._torso(obs, c.torso_grasp),
                     base=self._drive(obs, None))

    def _carry(self, obs: Observation, base: pin.SE3, beam: pin.SE3, tote: np.ndarray,
               tcp: dict[str, pin.SE3]) -> np.ndarray:
        c = self.config
        half = c.beam_half_section
        rim = tote[2] + c.tote_height
        carry_z = rim + self.carry_clearance + half
        dock = self._dock_pose(obs, tote)
        x, y, yaw = obs.base_pose
        docked = (math.hypot(dock[0] - x, dock[1] - y) < self.dock_tolerance[0]
                  and abs(_wrap(dock[2] - yaw)) < self.dock_tolerance[1])
        tote_rot = yaw_rotation(yaw_of(tote[3:]))
        if docked:
            # The arms place the beam over the tote; the base only holds its pose.
            goal_rot = _axis_onto(beam.rotation, tote_rot[:, 1])
            lowering = beam.translation[2] < carry_z - 0.02
            tol = 0.03 if lowering else 0.015
            xy_err = np.linalg.norm(beam.translation[:2] - tote[:2])
            turned = np.linalg.norm(pin.log3(goal_rot @ beam.rotation.T))
            aligned = xy_err < tol and turned < 2 * tol
            z = rim + self.release_clearance + half if aligned else carry_z
            goal = base.actInv(pin.SE3(goal_rot, np.array([*tote[:2], z])))
            drive = self._drive(obs, dock)
        else:
            # Carry pose fixed to the base: beam level, across the robot, over the rim height.
            rel_rot = base.rotation.T @ beam.rotation
            goal = pin.SE3(_axis_onto(rel_rot, np.array([0.0, 1.0, 0.0])),
                           np.array([self.carry_ahead, 0.0, carry_z]))
            lifted = beam.translation[2] > carry_z - 0.04
            drive = self._drive(obs, dock if lifted else None)
        # Step the beam toward its goal in the base frame (the base carries it the rest of
        # the way), and each hand rigidly with it.
        beam_next = base.act(step_toward(base.actInv(beam), goal, self.driver.limits))
        goals: dict[str, pin.SE3 | None] = {
            s: beam_next.act(beam.actInv(tcp[s])) for s in ARM_SIDES}
        grippers = {s: GRIPPER_CLOSED for s in ARM_SIDES}
        return self.driver.act(obs, goals, grippers, torso=self._torso(obs, c.torso_carry),
                               base=drive, hand_limits=self.carry_limits)

    def _release(self, obs: Observation, tcp: dict[str, pin.SE3]) -> np.ndarray:
        """Open over the tote; once open, lift the hands clear, then rest. Base stopped."""
        c = self.config
        d = self.driver
        goals: dict[str, pin.SE3 | None] = {}
        tote_top = obs.objects["tote_pose"][2] + c.tote_height
        for s in ARM_SIDES:
            if d.gripper(obs, s) > c.beam_half_section + 0.01:
                up = tcp[s].translation.copy()
                up[2] = tote_top + 0.25
                low = tcp[s].translation[2] < up[2] - 0.02
                goals[s] = pin.SE3(tcp[s].rotation, up) if low else None
            else:
                goals[s] = tcp[s]
        grippers = {s: GRIPPER_OPEN for s in ARM_SIDES}
        return d.act(obs, goals, grippers, torso=self._torso(obs, c.torso_carry),
                     base=self._drive(obs, None))
