"""`kitchen`: a CALVIN-style long-horizon toy kitchen (paper, "Kitchen").

A cabinet stands on the counter to the robot's left, its door hinged on the left edge and
pulled shut by a spring; a tomato lies inside. A stove to the right has four burners, each
with its own dial; a pot sits on one of them. In order: open the door and hold it (left
hand), take the tomato out while the door is held (right hand), put it in the pot, turn the
dial of the burner the pot is on. The pot stands on one of three train burners or, for
held-out evaluation, on the fourth.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from control.robot.description import ARM_SIDES, RobotDescription
from control.sim.backend import SimBackend
from control.sim.world import OBJECT_CONAFFINITY, OBJECT_CONTYPE, object_box
from control.tasks.base import Observation, Split, Task, body_pose, set_free_body
from control.tasks.motion import (
    AT_APPROACH,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    ArmDriver,
    MotionLimits,
    top_down,
    yaw_rotation,
)


@dataclass(frozen=True)
class KitchenConfig:
    table_height: float = 0.75  # m, counter top: the height the pick task's reach is set for
    table_center: tuple[float, float] = (0.70, 0.0)  # near edge just ahead of the base
    table_half: tuple[float, float] = (0.28, 0.60)
    torso_height: float = 0.32  # gantry position for this counter
    # Cabinet: a box open toward the robot, standing on the counter left of centre.
    cabinet_front: float = 0.64  # x of the front plane; the open door's handle stays in reach
    cabinet_y: tuple[float, float] = (0.0, 0.24)  # interior, across the robot
    cabinet_depth: float = 0.20  # interior, so the tilted hand reaches every corner
    cabinet_height: float = 0.18  # interior: wrist clears the ceiling, handle within top-down reach
    cabinet_wall: float = 0.02
    # Door: hinged on its left edge (+y), it swings toward the robot and to the left, so the
    # left hand holds it while the right hand reaches past it.
    door_thickness: float = 0.012
    door_gap: float = 0.002  # closed door to the cabinet front: no contact at rest
    door_mass: float = 0.5  # kg
    door_stiffness: float = 0.8  # N·m/rad: ~6 N at the handle when open, well under the grip
    door_preload: float = 0.3  # rad the spring's rest angle lies past shut: it stays shut
    door_damping: float = 0.08  # N·m·s/rad: closes in well under a second, little bounce
    door_max: float = 1.75  # rad, hinge stop (100°)
    handle_from_edge: float = 0.04  # handle centre in from the door's free edge (m)
    handle_height: float = 0.035  # bar above the door's top edge: fingertips clear the top
    handle_length: float = 0.06  # between its posts: room for the 24 mm wide fingers
    handle_radius: float = 0.008
    open_angle: float = 1.0  # rad (57°): the door counts as open
    hold_angle: float = 1.2  # rad the expert opens it to: margin over `open_angle`
    # Tomato: a sphere inside the cabinet; soft skin: rolling resistance, it does not roll off.
    tomato_radius: float = 0.03
    tomato_mass: float = 0.10  # kg
    tomato_friction: tuple[float, float, float] = (1.0, 0.005, 0.003)  # slide, spin, roll
    tomato_x: tuple[float, float] = (0.69, 0.74)  # placement region inside the cabinet
    tomato_y: tuple[float, float] = (0.07, 0.15)  # open fingers clear both side walls
    # Stove: a slab on the counter right of centre, burners on a 2×2 grid, dials in a row at
    # its front edge, each dial turning its burner on.
    stove_x: tuple[float, float] = (0.44, 0.84)
    stove_y: tuple[float, float] = (-0.40, -0.03)
    stove_thickness: float = 0.02
    burners: tuple[tuple[float, float], ...] = ((0.63, -0.12), (0.63, -0.28),
                                                (0.76, -0.12), (0.76, -0.28))
    burners_train: tuple[int, ...] = (0, 2, 3)
    burners_test: tuple[int, ...] = (1,)
    pot_jitter: float = 0.012  # m, pot centre around its burner's
    dial_positions: tuple[tuple[float, float], ...] = ((0.48, -0.15), (0.48, -0.25),
                                                      (0.48, -0.07), (0.48, -0.33))
    dial_yaw: float = -0.6  # rad, grip axis at zero: the wrist turns from -0.6 to +0.65
    dial_radius: float = 0.02
    dial_fin: tuple[float, float, float] = (0.006, 0.02, 0.014)  # grip fin half extents
    dial_friction: float = 0.05  # N·m friction loss: a dial stays where it is turned
    dial_max: float = 1.6  # rad, dial stop
    dial_on: float = 1.0  # rad the dial of the pot's burner must be turned past
    dial_target: float = 1.25  # rad the expert turns it to
    # Pot: fixed on its burner (a placement, like the pick bin), open top.
    pot_inner_radius: float = 0.055  # almost twice the tomato: an easy drop
    pot_wall: float = 0.006
    pot_height: float = 0.06
    max_steps: int = 600  # 30 s at 20 Hz; the expert needs about 12 s


def default_config() -> KitchenConfig:
    return KitchenConfig()


def _hinge(c: KitchenConfig) -> np.ndarray:
    """Door hinge axis point: the door's front face at its left edge, counter height."""
    return np.array([c.cabinet_front - c.door_gap - c.door_thickness,
                     c.cabinet_y[1] + c.cabinet_wall, c.table_height])


def _shelf(c: KitchenConfig) -> float:
    """Height of the cabinet floor the tomato lies on."""
    return c.table_height + c.cabinet_wall


def _door_top(c: KitchenConfig) -> float:
    return _shelf(c) + c.cabinet_height + c.cabinet_wall


def _door_width(c: KitchenConfig) -> float:
    return c.cabinet_y[1] - c.cabinet_y[0] + 2 * c.cabinet_wall


def _door_rotation(angle: float) -> np.ndarray:
    """The hinge turns about -z: a positive angle swings the free edge toward the robot."""
    return yaw_rotation(-angle)


def handle_position(c: KitchenConfig, angle: float) -> np.ndarray:
    """Centre of the handle bar with the door open ``angle`` rad."""
    local = np.array([c.door_thickness / 2, -(_door_width(c) - c.handle_from_edge),
                      _door_top(c) - c.table_height + c.handle_height])
    return _hinge(c) + _door_rotation(angle) @ local


def _in_cabinet(p: np.ndarray, c: KitchenConfig) -> bool:
    floor = _shelf(c)
    return bool(c.cabinet_front < p[0] < c.cabinet_front + c.cabinet_depth
                and c.cabinet_y[0] < p[1] < c.cabinet_y[1]
                and floor < p[2] < floor + c.cabinet_height)


def _in_pot(p: np.ndarray, pot: np.ndarray, c: KitchenConfig) -> bool:
    rel = p - pot
    return bool(np.hypot(rel[0], rel[1]) < c.pot_inner_radius and 0 < rel[2] < c.pot_height)


def _resting_in_pot(p: np.ndarray, pot: np.ndarray, c: KitchenConfig) -> bool:
    """In the pot and down on its floor: let go, not still held above it."""
    return _in_pot(p, pot, c) and p[2] - pot[2] < c.pot_wall + c.tomato_radius * 1.3


class KitchenTask(Task):
    name = "kitchen"
    subtask_names = ("open_door", "pick_tomato", "tomato_in_pot", "turn_dial")
    # Mid-task: the door is open and the right hand reaches for, or carries, the tomato.
    perturb_window = (50, 170)

    def __init__(self, config: KitchenConfig | None = None) -> None:
        self.config = config or default_config()
        self._burner = self.config.burners_train[0]

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    def movable_bodies(self) -> tuple[str, ...]:
        return ("tomato",)

    # -- world --------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        wood, steel = [0.62, 0.47, 0.33, 1], [0.55, 0.57, 0.60, 1]
        table = spec.worldbody.add_body(name="table", pos=[*c.table_center, c.table_height / 2])
        object_box(table, "table_top", [c.table_half[0], c.table_half[1], c.table_height / 2],
             [0.85, 0.85, 0.82, 1])
        self._build_cabinet(spec, wood)
        self._build_stove(spec, steel)
        tomato = spec.worldbody.add_body(name="tomato", pos=[0, 0, -1])
        tomato.add_freejoint()
        geom = tomato.add_geom(name="tomato_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                               size=[c.tomato_radius, 0, 0], rgba=[0.85, 0.12, 0.08, 1])
        geom.mass = c.tomato_mass
        geom.friction = list(c.tomato_friction)
        geom.condim = 6  # rolling friction: a soft tomato stops where it is pushed
        geom.contype, geom.conaffinity = OBJECT_CONTYPE, OBJECT_CONAFFINITY
        pot = spec.worldbody.add_body(name="pot", mocap=True,
                                      pos=[*c.burners[0], c.table_height + c.stove_thickness])
        r, w, h = c.pot_inner_radius, c.pot_wall, c.pot_height
        _cylinder(pot, "pot_floor", r + w, w / 2, steel, pos=[0, 0, w / 2])
        sides = 16
        for i in range(sides):
            a = 2 * np.pi * i / sides
            wall = object_box(pot, f"pot_wall{i}", [w / 2, (r + w) * np.tan(np.pi / sides), h / 2],
                        [0.3, 0.3, 0.33, 1], pos=[(r + w / 2) * np.cos(a),
                                                  (r + w / 2) * np.sin(a), h / 2])
            wall.quat = [np.cos(a / 2), 0, 0, np.sin(a / 2)]

    def _build_cabinet(self, spec: mujoco.MjSpec, rgba: list[float]) -> None:
        c = self.config
        t = c.cabinet_wall
        floor_z = _shelf(c)
        x0, x1 = c.cabinet_front, c.cabinet_front + c.cabinet_depth
        y0, y1 = c.cabinet_y
        cx, cy = (x0 + x1 + t) / 2, (y0 + y1) / 2
        half_x, half_y = (x1 - x0 + t) / 2, (y1 - y0) / 2 + t
        cab = spec.worldbody.add_body(name="cabinet")
        top = floor_z + c.cabinet_height
        object_box(cab, "cabinet_floor", [half_x, half_y, t / 2], rgba,
             pos=[cx, cy, c.table_height + t / 2])
        object_box(cab, "cabinet_top", [half_x, half_y, t / 2], rgba, pos=[cx, cy, top + t / 2])
        object_box(cab, "cabinet_back", [t / 2, half_y, c.cabinet_height / 2], rgba,
             pos=[x1 + t / 2, cy, floor_z + c.cabinet_height / 2])
        for name, y in (("cabinet_right", y0 - t / 2), ("cabinet_left", y1 + t / 2)):
            object_box(cab, name, [half_x, t / 2, c.cabinet_height / 2], rgba,
                 pos=[cx, y, floor_z + c.cabinet_height / 2])
        door = spec.worldbody.add_body(name="door", pos=_hinge(c).tolist())
        hinge = door.add_joint(name="door_hinge", type=mujoco.mjtJoint.mjJNT_HINGE,
                               axis=[0, 0, -1], range=[0, c.door_max])
        hinge.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        hinge.stiffness = [c.door_stiffness, 0, 0]
        hinge.springref = -c.door_preload
        hinge.damping = [c.door_damping, 0, 0]
        height, width = _door_top(c) - c.table_height, _door_width(c)
        clear = 0.003  # the door's bottom edge off the counter: the hinge alone holds it
        panel = object_box(door, "door_panel",
                           [c.door_thickness / 2, width / 2, (height - clear) / 2],
                           [0.75, 0.60, 0.45, 1],
                           pos=[c.door_thickness / 2, -width / 2, (height + clear) / 2])
        panel.mass = c.door_mass
        bar = handle_position(c, 0.0) - _hinge(c)
        handle_rgba = [0.2, 0.2, 0.22, 1]
        grip = _cylinder(door, "door_handle", c.handle_radius, c.handle_length / 2, handle_rgba,
                         pos=bar.tolist())
        grip.quat = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # along the door (local y)
        grip.mass = 0.05
        post_half = (c.handle_height + c.handle_radius) / 2
        for i, side in enumerate((-1.0, 1.0)):
            post = object_box(door, f"door_handle_post{i}", [0.006, 0.006, post_half], handle_rgba,
                        pos=[bar[0], bar[1] + side * (c.handle_length / 2 + 0.006),
                             height + post_half])
            post.mass = 0.02

    def _build_stove(self, spec: mujoco.MjSpec, rgba: list[float]) -> None:
        c = self.config
        top = c.table_height + c.stove_thickness
        stove = spec.worldbody.add_body(name="stove")
        (x0, x1), (y0, y1) = c.stove_x, c.stove_y
        object_box(stove, "stove_top", [(x1 - x0) / 2, (y1 - y0) / 2, c.stove_thickness / 2], rgba,
             pos=[(x0 + x1) / 2, (y0 + y1) / 2, c.table_height + c.stove_thickness / 2])
        for i, (bx, by) in enumerate(c.burners):
            ring = _cylinder(stove, f"burner{i}", 0.05, 0.0005, [0.12, 0.12, 0.12, 1],
                             pos=[bx, by, top + 0.0005])
            ring.contype = ring.conaffinity = 0
        fin = c.dial_fin
        base_half = 0.006
        for i, (dx, dy) in enumerate(c.dial_positions):
            dial = spec.worldbody.add_body(name=f"dial{i}", pos=[dx, dy, top],
                                           quat=[np.cos(c.dial_yaw / 2), 0, 0,
                                                 np.sin(c.dial_yaw / 2)])
            joint = dial.add_joint(name=f"dial{i}_hinge", type=mujoco.mjtJoint.mjJNT_HINGE,
                                   axis=[0, 0, 1], range=[0, c.dial_max])
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.frictionloss = c.dial_friction
            joint.damping = [0.02, 0, 0]
            joint.armature = 1e-4  # a light knob stays stable under the finger contacts
            knob_rgba = [0.1, 0.1, 0.1, 1]
            base = _cylinder(dial, f"dial{i}_base", c.dial_radius, base_half, knob_rgba,
                             pos=[0, 0, base_half])
            base.mass = 0.02
            grip = object_box(dial, f"dial{i}_fin", list(fin), [0.85, 0.85, 0.85, 1],
                        pos=[0, 0, 2 * base_half + fin[2]])
            grip.mass = 0.01

    def reset(self, sim: SimBackend, rng: np.random.Generator, split: Split) -> dict[str, object]:
        c = self.config
        burners = c.burners_train if split == "train" else c.burners_test
        self._burner = burners[int(rng.integers(len(burners)))]
        jitter = rng.uniform(-c.pot_jitter, c.pot_jitter, 2)
        pot_xy = np.asarray(c.burners[self._burner]) + jitter
        sim.data.mocap_pos[sim.model.body("pot").mocapid[0]] = [
            *pot_xy, c.table_height + c.stove_thickness]
        tomato_xy = np.array([rng.uniform(*c.tomato_x), rng.uniform(*c.tomato_y)])
        set_free_body(sim, "tomato", np.array([
            *tomato_xy, _shelf(c) + c.tomato_radius + 1e-4]), 0.0)
        for name in ("door_hinge", *(f"dial{i}_hinge" for i in range(len(c.dial_positions)))):
            joint = sim.model.joint(name)
            sim.data.qpos[joint.qposadr[0]] = 0.0
            sim.data.qvel[joint.dofadr[0]] = 0.0
        driver = ArmDriver(sim.robot)
        sim.set_joint_positions(driver.home_positions(c.torso_height))
        return {"burner": self._burner, "pot": [float(v) for v in pot_xy],
                "tomato": [float(v) for v in tomato_xy]}

    # -- state ----------------------------------------------------------------------------
    def objects(self, sim: SimBackend) -> dict[str, np.ndarray]:
        c = self.config
        onehot = np.zeros(len(c.burners))
        onehot[self._burner] = 1.0
        dials = [sim.data.joint(f"dial{i}_hinge").qpos[0] for i in range(len(c.dial_positions))]
        return {
            "door_angle": sim.data.joint("door_hinge").qpos.copy(),
            "tomato_pose": body_pose(sim, "tomato"),
            "pot_position": sim.data.body("pot").xpos.copy(),
            "burner": onehot,
            "dial_angles": np.array(dials),
        }

    def subtask_status(self, sim: SimBackend) -> tuple[bool, ...]:
        c = self.config
        door = float(sim.data.joint("door_hinge").qpos[0])
        tomato = sim.data.body("tomato").xpos
        pot = sim.data.body("pot").xpos
        opened = door > c.open_angle
        # Out of the cabinet, clear of the counter, with the door still held open.
        lifted = tomato[2] > _shelf(c) + c.tomato_radius + 0.03
        picked = opened and lifted and not _in_cabinet(tomato, c)
        dial = float(sim.data.joint(f"dial{self._burner}_hinge").qpos[0])
        return opened, picked, _resting_in_pot(tomato, pot, c), dial > c.dial_on

    def expert(self, robot: RobotDescription) -> KitchenExpert:
        return KitchenExpert(robot, self.config)


def _cylinder(body: mujoco.MjsBody, name: str, radius: float, half_height: float,
              rgba: list[float], pos: list[float]) -> mujoco.MjsGeom:
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                         size=[radius, half_height, 0], rgba=rgba, pos=pos)
    geom.contype, geom.conaffinity = OBJECT_CONTYPE, OBJECT_CONAFFINITY
    return geom


def tilted(yaw: float, pitch: float) -> np.ndarray:
    """Rotation of a TCP pointing along heading ``yaw``, ``pitch`` below horizontal, its
    fingers closing horizontally: how a hand reaches into a cabinet under its ceiling."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                        -np.sin(pitch)])
    z = -forward  # the gripper points along its -z
    y = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    return np.column_stack([np.cross(y, z), y, z])


class KitchenExpert:
    """Left hand: grasp the handle, swing the door open along its arc, hold it while the
    tomato is inside or the right arm is in the door's path, then let go. Right hand: reach
    into the cabinet along a tilted line, grasp the tomato, back out, carry it round the
    cabinet to the pot, drop it; then grasp the pot's dial top-down and turn it. Every choice
    is made afresh from the observation."""

    reach_yaw = 0.1  # heading of the right hand into the cabinet: nearly square to its front
    reach_pitch = 0.7  # rad below horizontal: fingers reach the floor, wrist clears the ceiling
    entry_distance = 0.20  # m back along the reach line: fingertips outside the cabinet
    # Grasp point below the tomato's centre (m): the reach line runs that much lower, so the
    # palm clears the cabinet top's front edge for a tomato at the back of its region (it
    # grazed it: the direct expert's stiff arm slid past, a hand on the leader stopped).
    grasp_below = 0.01
    carry_clearance = 0.05  # tomato bottom above the pot rim while carrying (m)
    release_height = 0.015  # tomato centre above the pot rim when it is let go (m)
    approach_height = 0.05  # top-down pre-grasp above a handle or dial: the handle is high (m)
    door_lead = 0.2  # rad the handle goal runs ahead of the door while opening
    dial_lead = 0.3  # rad the wrist goal runs ahead of the dial while turning
    reach_door = 0.9  # rad: the door is far enough open for the right hand to come in

    # Left arm posture the IK null space pulls toward while it works the door: of the IK
    # solutions holding the handle at `hold_angle`, the one farthest from the joint limits, so
    # holding is a fixed point. Pulled toward the home posture instead, the arm drifts along
    # its redundant direction into the wrist limits while it holds, twists the handle, lets go.
    DOOR_POSTURE = (-1.69, 1.19, -0.96, -1.95, 2.51, -1.73, 1.69)

    def __init__(self, robot: RobotDescription, config: KitchenConfig) -> None:
        self.config = config
        self.driver = ArmDriver(robot, MotionLimits(speed=0.30))
        self.home_left = self.driver.rest["left"]
        self.reach_rot = tilted(self.reach_yaw, self.reach_pitch)
        self.reach_dir = -self.reach_rot[:, 2]
        self.on_path = True  # (tasks.base.Expert)
        self._hand_on_path = {s: True for s in ARM_SIDES}  # this step's, per hand

    def act(self, obs: Observation) -> np.ndarray:
        c = self.config
        d = self.driver
        door = float(obs.objects["door_angle"][0])
        tomato = obs.objects["tomato_pose"][:3]
        pot = obs.objects["pot_position"]
        burner = int(np.argmax(obs.objects["burner"]))
        dial = float(obs.objects["dial_angles"][burner])
        tcp = {s: d.tcp(obs, s) for s in ARM_SIDES}
        goals: dict[str, pin.SE3 | None] = {s: None for s in ARM_SIDES}
        grippers = {s: GRIPPER_OPEN for s in ARM_SIDES}
        in_pot = _resting_in_pot(tomato, pot, c)
        # The door must stay open while the tomato is inside, or while the right arm could
        # be in its way when it swings shut.
        right = tcp["right"].translation
        in_swing = (right[1] > c.stove_y[1] - 0.03
                    and right[0] > _hinge(c)[0] - _door_width(c) - 0.05)
        need_door = not in_pot and (_in_cabinet(tomato, c) or (in_swing and door > 0.3))
        d.rest["left"] = np.array(self.DOOR_POSTURE) if need_door else self.home_left
        goals["left"], grippers["left"] = self._door(obs, tcp["left"], door, need_door)
        if in_pot:
            goals["right"], grippers["right"] = self._dial(obs, tcp["right"], burner, dial)
        else:
            goals["right"], grippers["right"] = self._tomato(obs, tcp["right"], tomato, pot,
                                                             door)
        self.on_path = all(self._hand_on_path.values())
        return d.act(obs, goals, grippers, torso=c.torso_height)

    # -- left hand: the door ---------------------------------------------------------------
    def _door(self, obs: Observation, tcp: pin.SE3, door: float,
              need: bool) -> tuple[pin.SE3 | None, float]:
        c = self.config
        d = self.driver
        handle = handle_position(c, door)
        here = tcp.translation
        opening = d.gripper(obs, "left")
        r = c.handle_radius
        held = r - 0.005 < opening < r + 0.006 and np.linalg.norm(here - handle) < 0.025
        # Backing off a grasp closed on nothing is recovering; the rest is on the way.
        self._hand_on_path["left"] = True
        if not need:
            # Let go and rise clear of the handle before going back to rest.
            if opening < r + 0.012 or here[2] < handle[2] + 0.04:
                up = np.array([*here[:2], handle[2] + 0.06])
                return pin.SE3(tcp.rotation, up), GRIPPER_OPEN
            return None, GRIPPER_OPEN
        if held:
            angle = min(door + self.door_lead, c.hold_angle)
            normal = _door_rotation(angle)[:, 0]
            rot = top_down(normal, tcp.rotation)
            return pin.SE3(rot, handle_position(c, angle)), GRIPPER_CLOSED
        rot = top_down(_door_rotation(door)[:, 0], d.home_rotation("left"))
        pre = handle + np.array([0.0, 0.0, self.approach_height])
        if opening < r - 0.005:
            # Closed on nothing: open and back off upward.
            self._hand_on_path["left"] = False
            return pin.SE3(rot, np.array([*here[:2], max(here[2], pre[2])])), GRIPPER_OPEN
        self._hand_on_path["left"] = self._at_top_down_path(tcp, rot, handle, pre)
        return self._top_down_grasp(tcp, rot, handle, pre)

    # -- right hand: the tomato ------------------------------------------------------------
    def _tomato(self, obs: Observation, tcp: pin.SE3, tomato: np.ndarray, pot: np.ndarray,
                door: float) -> tuple[pin.SE3 | None, float]:
        c = self.config
        d = self.driver
        here = tcp.translation
        opening = d.gripper(obs, "right")
        r = c.tomato_radius
        held = r - 0.008 < opening < r + 0.004 and np.linalg.norm(here - tomato) < 0.03
        inside = here[0] > c.cabinet_front - 0.02 and here[1] > c.cabinet_y[0] - 0.03
        self._hand_on_path["right"] = True
        if held:
            rim = pot[2] + c.pot_height
            carry_z = rim + self.carry_clearance + r
            front = c.cabinet_front - 0.08  # the hand clear of the cabinet's front
            if _in_cabinet(tomato, c) or (tomato[0] > front and tomato[1] > c.cabinet_y[0]):
                # Back out along the reach line before turning toward the stove.
                goal = tomato - self.entry_distance * self.reach_dir
                goal[0] = min(goal[0], front - 0.01)
                return pin.SE3(self.reach_rot, goal), GRIPPER_CLOSED
            carry = tilted(0.0, self.reach_pitch)
            if tomato[1] > c.stove_y[1] - 0.06:
                # In front of the cabinet: sideways to the stove, keeping off its wall.
                return pin.SE3(carry, np.array([front - 0.02, pot[1], carry_z])), GRIPPER_CLOSED
            xy_err = np.linalg.norm(tomato[:2] - pot[:2])
            if xy_err < 0.015:
                if tomato[2] < rim + self.release_height + r * 0.5:
                    return tcp, GRIPPER_OPEN
                return pin.SE3(carry, np.array([*pot[:2], rim + self.release_height])), \
                    GRIPPER_CLOSED
            if tomato[2] < carry_z - 0.03 and xy_err > 0.05:
                return pin.SE3(carry, np.array([*here[:2], carry_z])), GRIPPER_CLOSED
            return pin.SE3(carry, np.array([*pot[:2], carry_z])), GRIPPER_CLOSED
        # Open just enough around the tomato that the fingers clear the cabinet's walls.
        wide = r + 0.007
        if _in_cabinet(tomato, c) and door < self.reach_door and not inside:
            return None, wide  # wait clear of the swinging door
        if opening < r - 0.008:
            # Closed on nothing: open, and back off along the reach line.
            self._hand_on_path["right"] = False
            return pin.SE3(self.reach_rot, here - 0.02 * self.reach_dir), wide
        grasp = tomato - np.array([0.0, 0.0, self.grasp_below])
        entry = grasp - self.entry_distance * self.reach_dir
        # Distance of the hand from the reach line, and how far along it the hand is.
        along = float(np.dot(here - entry, self.reach_dir))
        off_line = np.linalg.norm(here - entry - along * self.reach_dir)
        turned = np.linalg.norm(pin.log3(self.reach_rot.T @ tcp.rotation))
        if off_line < 0.012 and turned < 0.15 and along > -0.02:
            near = np.linalg.norm(here - grasp) < 0.012
            return pin.SE3(self.reach_rot, grasp), GRIPPER_CLOSED if near else wide
        # Off the reach line it recovers (straight back out first, inside the cabinet),
        # until it is at the line's entry point, where a demonstration's reach begins.
        self._hand_on_path["right"] = bool(np.linalg.norm(here - entry) < AT_APPROACH[0]
                                           and turned < AT_APPROACH[1])
        if inside and off_line > 0.03:
            # Off the line inside the cabinet: straight back out before lining up.
            return pin.SE3(self.reach_rot, here - 0.05 * self.reach_dir), wide
        return pin.SE3(self.reach_rot, entry), wide

    # -- right hand: the dial --------------------------------------------------------------
    def _dial(self, obs: Observation, tcp: pin.SE3, burner: int,
              dial: float) -> tuple[pin.SE3 | None, float]:
        c = self.config
        d = self.driver
        here = tcp.translation
        opening = d.gripper(obs, "right")
        top = c.table_height + c.stove_thickness
        grasp = np.array([*c.dial_positions[burner], top + 0.032])
        pre = grasp + np.array([0.0, 0.0, self.approach_height])
        fin = c.dial_fin[0]
        held = fin - 0.005 < opening < fin + 0.006 and np.linalg.norm(here - grasp) < 0.02
        self._hand_on_path["right"] = True
        if dial >= c.dial_target - 0.05:
            # Turned: let go and rise clear of the stove.
            if here[2] < pre[2] - 0.02:
                return pin.SE3(tcp.rotation, np.array([*here[:2], pre[2]])), GRIPPER_OPEN
            return None, GRIPPER_OPEN
        if held:
            angle = min(dial + self.dial_lead, c.dial_target)
            axis = yaw_rotation(c.dial_yaw + angle)[:, 0]
            return pin.SE3(top_down(axis, tcp.rotation), grasp), GRIPPER_CLOSED
        axis = yaw_rotation(c.dial_yaw + dial)[:, 0]
        rot = top_down(axis, d.home_rotation("right"))
        if opening < fin - 0.005:
            self._hand_on_path["right"] = False
            return pin.SE3(rot, np.array([*here[:2], max(here[2], pre[2])])), GRIPPER_OPEN
        self._hand_on_path["right"] = self._at_top_down_path(tcp, rot, grasp, pre)
        return self._top_down_grasp(tcp, rot, grasp, pre)

    @staticmethod
    def _at_top_down_path(tcp: pin.SE3, rot: np.ndarray, grasp: np.ndarray,
                          pre: np.ndarray) -> bool:
        """Where `_top_down_grasp` goes down from, turned to it: over the grasp, or at the
        approach point above it."""
        turned = np.linalg.norm(pin.log3(rot.T @ tcp.rotation))
        here = tcp.translation
        return bool(turned < AT_APPROACH[1] and (
            np.linalg.norm(here[:2] - grasp[:2]) < 0.012
            or np.linalg.norm(here - pre) < AT_APPROACH[0]))

    @staticmethod
    def _top_down_grasp(tcp: pin.SE3, rot: np.ndarray, grasp: np.ndarray,
                        pre: np.ndarray) -> tuple[pin.SE3, float]:
        """Above the grasp point, turned; then straight down, closing at the bottom."""
        here = tcp.translation
        xy_off = np.linalg.norm(here[:2] - grasp[:2])
        turned = np.linalg.norm(pin.log3(rot.T @ tcp.rotation))
        if xy_off < 0.012 and turned < 0.15:
            near = np.linalg.norm(here - grasp) < 0.012
            return pin.SE3(rot, grasp), GRIPPER_CLOSED if near else GRIPPER_OPEN
        if here[2] < pre[2] - 0.03 and xy_off > 0.03:
            return pin.SE3(rot, np.array([*here[:2], pre[2]])), GRIPPER_OPEN  # up, then across
        return pin.SE3(rot, pre), GRIPPER_OPEN
