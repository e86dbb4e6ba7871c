"""MuJoCo worlds: the follower robot in a task scene, and the leader device on its stand.

Both start from `control.robot.models.mujoco_spec` (the shared URDF). This module adds what
only the simulation needs: floor and lights, wrist cameras on the camera frames, one MIT-style
actuator per actuated joint, contact groups, solver options.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from control.robot import models
from control.robot.description import RobotDescription

# Contact groups (MuJoCo collides a pair when contype & conaffinity is set either way).
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 0  # robot links never collide with each other
OBJECT_CONTYPE, OBJECT_CONAFFINITY = 1, 3  # objects and furniture collide with all
FLOOR_CONTYPE, FLOOR_CONAFFINITY = 1, 1  # the floor holds objects, not the (jointed) base


@dataclass(frozen=True)
class WorldConfig:
    timestep: float = 0.002  # s; 500 Hz physics, the rate of the real joint loop
    integrator: int = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)  # stable stiff PD
    finger_friction: tuple[float, float, float] = (1.6, 0.02, 0.002)  # slide, spin, roll
    shadows: bool = False  # offscreen shadows cost ~50 ms a frame on llvmpipe (DESIGN §10)
    max_image: tuple[int, int] = (480, 640)  # largest offscreen frame (height, width)
    hand_max_torque: float = 30.0  # N·m a person can put on a leader joint through the handle


HAND_PREFIX = "hand_"  # the person's hand on the leader, as actuators (see leader_world)


def object_box(body: mujoco.MjsBody, name: str, half: list[float], rgba: list[float],
               pos: list[float] | None = None) -> mujoco.MjsGeom:
    """A box of furniture or a task object: collides with the robot and other objects."""
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=half, rgba=rgba)
    if pos is not None:
        geom.pos = pos
    geom.contype, geom.conaffinity = OBJECT_CONTYPE, OBJECT_CONAFFINITY
    return geom


def _add_mit_actuators(spec: mujoco.MjSpec, robot: RobotDescription, prefix: str = "",
                       max_force: float | None = None) -> None:
    """One general actuator per joint whose gains are set per command:
    force = kp·ctrl − kp·q − kd·q̇ + bias0, i.e. the motor firmware's PD with
    ctrl = p and bias0 = kd·v + τ_ff, clamped to the joint's effort limit.
    Putting the PD inside MuJoCo lets the implicit integrator treat kd stably."""
    for name, limit in robot.joint_limits().items():
        effort = limit.effort if max_force is None else min(2 * limit.effort, max_force)
        act = spec.add_actuator()
        act.name = prefix + name
        act.target = name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = 0.0
        act.biasprm[:3] = [0.0, 0.0, 0.0]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-effort, effort]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def _robot_contacts(spec: mujoco.MjSpec, finger_friction: tuple[float, float, float]) -> None:
    for geom in spec.geoms:
        if geom.group != models.COLLISION_GROUP:
            continue
        geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
        if "finger" in geom.parent.name:
            geom.friction = list(finger_friction)
            geom.condim = 4  # torsional friction keeps a held beam from spinning
            geom.priority = 1  # finger friction and stiffness win over the object's
            geom.solref = [0.004, 1.0]  # stiff pads: a 25 N squeeze sinks in < 1 mm
            geom.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]


def _scene(spec: mujoco.MjSpec, config: WorldConfig) -> None:
    spec.option.timestep = config.timestep
    spec.option.integrator = config.integrator
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0  # firmer friction cones: grasps slip less
    spec.visual.quality.shadowsize = 4096 if config.shadows else 0
    spec.visual.global_.offheight, spec.visual.global_.offwidth = config.max_image
    world = spec.worldbody
    floor = world.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [0, 0, 0.05]
    floor.rgba = [0.82, 0.82, 0.80, 1]
    floor.contype, floor.conaffinity = FLOOR_CONTYPE, FLOOR_CONAFFINITY
    for pos, diffuse in (((0, 0, 3.0), 0.7), ((2.0, -2.0, 3.0), 0.3)):
        light = world.add_light()
        light.pos = list(pos)
        light.dir = list(-np.asarray(pos) / np.linalg.norm(pos))
        light.diffuse = [diffuse] * 3
        light.castshadow = config.shadows
    overview = world.add_camera()
    overview.name = "overview"
    overview.pos = [2.3, -1.6, 1.9]
    overview.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    overview.targetbody = "torso_link"


def _wrist_cameras(spec: mujoco.MjSpec, robot: RobotDescription) -> None:
    for cam in robot.cameras:
        body = spec.body(f"{cam.name}_camera")
        camera = body.add_camera()
        camera.name = cam.name
        camera.fovy = cam.fovy


def follower_world(robot: RobotDescription,
                   add_task: Callable[[mujoco.MjSpec], None] | None = None,
                   config: WorldConfig | None = None) -> mujoco.MjModel:
    config = config or WorldConfig()
    spec = models.mujoco_spec(robot)
    _scene(spec, config)
    _robot_contacts(spec, config.finger_friction)
    _wrist_cameras(spec, robot)
    _add_mit_actuators(spec, robot)
    if add_task is not None:
        add_task(spec)
    return spec.compile()


def leader_world(robot: RobotDescription, config: WorldConfig | None = None) -> mujoco.MjModel:
    config = config or WorldConfig()
    spec = models.mujoco_spec(robot)
    spec.option.timestep = config.timestep
    spec.option.integrator = config.integrator
    for geom in spec.geoms:  # the leader touches nothing but the operator's hand
        geom.contype = geom.conaffinity = 0
    _add_mit_actuators(spec, robot)
    # A simulated person moves the handle with a hand-and-arm impedance; as actuators it is
    # integrated implicitly like the motors (an explicit stiff spring on light wrist links
    # would blow up at 2 ms), and a person's strength is bounded.
    _add_mit_actuators(spec, robot, prefix=HAND_PREFIX, max_force=config.hand_max_torque)
    return spec.compile()
