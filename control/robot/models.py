"""Load the robot description into MuJoCo, Pinocchio and Viser.

All three read the same URDF string from `control.robot.urdf`; what URDF cannot express
(rotor armature, MuJoCo compiler options) is added here from the same description so the
loaders stay in agreement.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path
from typing import Any

import mujoco
import pinocchio as pin

from control.robot import description
from control.robot.description import RobotDescription
from control.robot.urdf import to_urdf

# MuJoCo reads this extension element of the URDF; Pinocchio and yourdfpy ignore it.
_MUJOCO_EXTENSION = (
    '<mujoco><compiler discardvisual="false" fusestatic="false" angle="radian"/></mujoco>'
)
COLLISION_GROUP = 3  # collision geoms are not drawn by default (MuJoCo draws groups 0–2)


@functools.cache
def follower() -> RobotDescription:
    return description.follower()


@functools.cache
def leader() -> RobotDescription:
    return description.leader()


@functools.cache
def urdf_string(robot: RobotDescription) -> str:
    return to_urdf(robot)


def write_urdf(robot: RobotDescription, path: Path) -> Path:
    path.write_text(urdf_string(robot))
    return path


def armature(robot: RobotDescription) -> dict[str, float]:
    """Reflected rotor inertia per arm joint: matters for QDDs (gear² × rotor)."""
    return {
        name: j.actuator.armature
        for side in description.ARM_SIDES
        for name, j in zip(robot.arm_joint_names(side), robot.arm.joints, strict=True)
    }


def mujoco_spec(robot: RobotDescription) -> mujoco.MjSpec:
    """The robot as an editable MuJoCo spec (worlds add floor, lights, objects, actuators)."""
    xml = urdf_string(robot).replace(
        f'<robot name="{robot.name}">', f'<robot name="{robot.name}">\n{_MUJOCO_EXTENSION}', 1
    )
    spec = mujoco.MjSpec.from_string(xml)
    for name, value in armature(robot).items():
        spec.joint(name).armature = value
    for geom in spec.geoms:
        if geom.contype or geom.conaffinity:  # a collision geom (visual ones have none)
            geom.group = COLLISION_GROUP
    return spec


def pinocchio_model(robot: RobotDescription, mimic: bool = True) -> pin.Model:
    """Pinocchio model. With ``mimic`` the second finger follows the first (nq = actuated
    joints); without it every MuJoCo degree of freedom is a coordinate (for comparisons)."""
    model = pin.buildModelFromXML(urdf_string(robot), mimic=mimic)
    arm = armature(robot)
    for jid in range(1, model.njoints):
        name = model.names[jid]
        if name in arm:
            model.armature[model.joints[jid].idx_v] = arm[name]
    return model


def yourdfpy_urdf(robot: RobotDescription) -> Any:
    """The URDF as the yourdfpy object that `viser.extras.ViserUrdf` draws."""
    import yourdfpy

    return yourdfpy.URDF.load(io.StringIO(urdf_string(robot)), build_scene_graph=True,
                              load_meshes=False, build_collision_scene_graph=False)
