"""Render a RobotDescription as URDF with primitive geometry.

The URDF is what MuJoCo (MjSpec), Pinocchio and Viser (yourdfpy) all read, so every frame
the three must agree on (joints, tool centre points, cameras) is a link here.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence

from control.robot.description import ARM_SIDES, ArmJoint, RobotDescription

_ROBOT_RGBA = "0.72 0.74 0.78 1"
_MOTOR_RGBA = "0.15 0.16 0.18 1"
_FINGER_RGBA = "0.95 0.55 0.15 1"
_TINY = 0.05  # kg: mass of the virtual links of the planar base (MuJoCo needs mass > 0)


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.9g}" for v in values)


class _Builder:
    def __init__(self, name: str) -> None:
        self.root = ET.Element("robot", name=name)

    def link(self, name: str, mass: float | None = None,
             com: tuple[float, float, float] = (0.0, 0.0, 0.0),
             inertia: tuple[float, float, float] = (1e-5, 1e-5, 1e-5)) -> ET.Element:
        link = ET.SubElement(self.root, "link", name=name)
        if mass is not None:
            inertial = ET.SubElement(link, "inertial")
            ET.SubElement(inertial, "origin", xyz=_fmt(com), rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=f"{mass:.9g}")
            ixx, iyy, izz = inertia
            ET.SubElement(inertial, "inertia", ixx=f"{ixx:.9g}", iyy=f"{iyy:.9g}",
                          izz=f"{izz:.9g}", ixy="0", ixz="0", iyz="0")
        return link

    def shape(self, link: ET.Element, geometry: tuple[str, dict[str, str]],
              xyz: Sequence[float] = (0, 0, 0), rpy: Sequence[float] = (0, 0, 0),
              rgba: str = _ROBOT_RGBA, collide: bool = True) -> None:
        kinds = ("visual", "collision") if collide else ("visual",)
        for kind in kinds:
            el = ET.SubElement(link, kind)
            ET.SubElement(el, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
            geom = ET.SubElement(el, "geometry")
            ET.SubElement(geom, geometry[0], attrib=geometry[1])
            if kind == "visual":
                mat = ET.SubElement(el, "material", name=f"c_{rgba.replace(' ', '_')}")
                ET.SubElement(mat, "color", rgba=rgba)

    def joint(self, name: str, kind: str, parent: str, child: str,
              xyz: Sequence[float] = (0, 0, 0), rpy: Sequence[float] = (0, 0, 0),
              axis: Sequence[float] | None = None,
              limit: tuple[float, float, float, float] | None = None,
              damping: float | None = None, mimic: str | None = None) -> None:
        j = ET.SubElement(self.root, "joint", name=name, type=kind)
        ET.SubElement(j, "parent", link=parent)
        ET.SubElement(j, "child", link=child)
        ET.SubElement(j, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
        if axis is not None:
            ET.SubElement(j, "axis", xyz=_fmt(axis))
        if limit is not None:
            lo, hi, effort, vel = limit
            ET.SubElement(j, "limit", lower=f"{lo:.9g}", upper=f"{hi:.9g}",
                          effort=f"{effort:.9g}", velocity=f"{vel:.9g}")
        if damping is not None:
            ET.SubElement(j, "dynamics", damping=f"{damping:.9g}", friction="0")
        if mimic is not None:
            ET.SubElement(j, "mimic", joint=mimic, multiplier="1", offset="0")

    def to_string(self) -> str:
        ET.indent(self.root)
        return '<?xml version="1.0"?>\n' + ET.tostring(self.root, encoding="unicode") + "\n"


def _box(size: Sequence[float]) -> tuple[str, dict[str, str]]:
    return "box", {"size": _fmt([2 * s for s in size])}


def _cyl(radius: float, length: float) -> tuple[str, dict[str, str]]:
    return "cylinder", {"radius": f"{radius:.9g}", "length": f"{length:.9g}"}


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    side = mass * (3 * radius**2 + length**2) / 12.0
    return side, side, 0.5 * mass * radius**2


def _box_inertia(mass: float, half: Sequence[float]) -> tuple[float, float, float]:
    a, b, c = (2 * h for h in half)
    return (mass * (b * b + c * c) / 12, mass * (a * a + c * c) / 12, mass * (a * a + b * b) / 12)


def _link_length(joints: Sequence[ArmJoint], i: int, tail: float) -> float:
    return joints[i + 1].offset if i + 1 < len(joints) else tail


def _add_arm(b: _Builder, robot: RobotDescription, side: str, mount_parent: str,
             mount_xyz: tuple[float, float, float]) -> None:
    arm = robot.arm
    roll = robot.mount_roll if side == "left" else -robot.mount_roll
    mount = f"{side}_mount"
    b.link(mount)
    b.joint(f"{side}_mount_fixed", "fixed", mount_parent, mount, xyz=mount_xyz, rpy=(roll, 0, 0))
    parent = mount
    tail = arm.gripper.flange_offset if arm.gripper else 0.02
    for i, j in enumerate(arm.joints):
        child = f"{side}_{j.suffix}_link"
        length = _link_length(arm.joints, i, tail)
        inertia = _cylinder_inertia(j.link_mass, j.link_radius, max(length, 2 * j.link_radius))
        link = b.link(child, j.link_mass, (0, 0, -j.link_com), inertia)
        # The motor as a short cylinder along the joint axis, then the tube to the next joint.
        axis_rpy = (0, math.pi / 2, 0) if j.axis[0] else (
            (math.pi / 2, 0, 0) if j.axis[1] else (0, 0, 0))
        b.shape(link, _cyl(j.link_radius, 2 * j.link_radius), rpy=axis_rpy, rgba=_MOTOR_RGBA,
                collide=False)
        if length > 2 * j.link_radius:
            b.shape(link, _cyl(j.link_radius * 0.8, length), xyz=(0, 0, -length / 2))
        b.joint(f"{side}_{j.suffix}", "revolute", parent, child, xyz=(0, 0, -j.offset),
                axis=j.axis, limit=(j.lower, j.upper, j.actuator.peak_torque,
                                    j.actuator.max_velocity), damping=j.damping)
        parent = child
    last = arm.joints[-1]
    if arm.gripper is None:
        handle = f"{side}_handle"
        link = b.link(handle, arm.handle_mass, (0, 0, -0.06), _cylinder_inertia(
            arm.handle_mass, 0.025, 0.12))
        b.shape(link, _cyl(0.025, 0.12), xyz=(0, 0, -0.06), rgba=_MOTOR_RGBA, collide=False)
        b.joint(f"{side}_handle_fixed", "fixed", parent, handle, xyz=(0, 0, -last.link_radius))
        b.link(robot.tcp_frame(side))
        b.joint(f"{side}_tcp_fixed", "fixed", handle, robot.tcp_frame(side), xyz=(0, 0, -0.12))
        return
    g = arm.gripper
    base = f"{side}_gripper_base"
    link = b.link(base, g.palm_mass, (0, 0, -g.palm_size[2]), _box_inertia(g.palm_mass,
                                                                          g.palm_size))
    b.shape(link, _box(g.palm_size), xyz=(0, 0, -g.palm_size[2]))
    b.joint(f"{side}_flange_fixed", "fixed", parent, base, xyz=(0, 0, -g.flange_offset))
    finger_half = (g.finger_width / 2, g.finger_thickness / 2, g.finger_length / 2)
    finger_inertia = _box_inertia(g.finger_mass, finger_half)
    z_finger = -2 * g.palm_size[2] - g.finger_length / 2
    for name, sign, mimic in (("a", 1.0, None), ("b", -1.0, robot.gripper_joint_name(side))):
        finger = f"{side}_finger_{name}"
        link = b.link(finger, g.finger_mass, (0, sign * finger_half[1], z_finger), finger_inertia)
        b.shape(link, _box(finger_half), xyz=(0, sign * finger_half[1], z_finger),
                rgba=_FINGER_RGBA)
        joint = robot.gripper_joint_name(side) if mimic is None else f"{side}_gripper_mimic"
        b.joint(joint, "prismatic", base, finger, axis=(0, sign, 0),
                limit=(0.0, g.finger_stroke, g.grip_force, g.max_speed), damping=2.0,
                mimic=mimic)
    b.link(robot.tcp_frame(side))
    b.joint(f"{side}_tcp_fixed", "fixed", base, robot.tcp_frame(side), xyz=(0, 0, -g.tcp_offset))
    for cam in robot.cameras:
        if cam.side == side:
            b.link(f"{cam.name}_camera")
            # Tilted toward the fingertips; MuJoCo and Viser cameras look along their -z.
            b.joint(f"{cam.name}_camera_fixed", "fixed", base, f"{cam.name}_camera",
                    xyz=cam.position, rpy=(0, math.radians(25.0), 0))


def to_urdf(robot: RobotDescription) -> str:
    b = _Builder(robot.name)
    half_width = robot.shoulder_width / 2
    if robot.base is None:
        # Leader: arms on a fixed stand.
        stand = b.link("stand", robot.torso_mass, (0, 0, robot.shoulder_height / 2),
                       _box_inertia(robot.torso_mass, (0.05, 0.1, robot.shoulder_height / 2)))
        b.shape(stand, _box((0.04, half_width * 0.7, robot.shoulder_height / 2)),
                xyz=(0, 0, robot.shoulder_height / 2), collide=False)
        for side in ARM_SIDES:
            y = half_width if side == "left" else -half_width
            _add_arm(b, robot, side, "stand", (0.0, y, robot.shoulder_height))
        return b.to_string()

    assert robot.torso_lift is not None
    bx, by, byaw = robot.base
    b.link("base_origin")
    parent = "base_origin"
    for axis_def, child in ((bx, "base_x_link"), (by, "base_y_link")):
        b.link(child, _TINY, inertia=(1e-4, 1e-4, 1e-4))
        b.joint(axis_def.name, "prismatic", parent, child, axis=axis_def.axis,
                limit=(axis_def.lower, axis_def.upper, axis_def.effort, axis_def.velocity),
                damping=axis_def.damping)
        parent = child
    half = robot.base_size
    base = b.link("base_link", robot.base_mass, (0, 0, robot.base_height / 2),
                  _box_inertia(robot.base_mass, half))
    b.shape(base, _box(half), xyz=(0, 0, robot.base_height - half[2]), rgba="0.2 0.22 0.25 1")
    b.joint(byaw.name, "revolute", parent, "base_link", axis=byaw.axis,
            limit=(byaw.lower, byaw.upper, byaw.effort, byaw.velocity), damping=byaw.damping)
    # The vertical gantry: a mast fixed to the base, the torso slides on it.
    mast_h = robot.torso_lift.upper + robot.shoulder_height + 0.1
    mast_x = robot.torso_offset - 0.16
    b.shape(base, _box((0.03, 0.06, mast_h / 2)), xyz=(mast_x, 0, robot.base_height + mast_h / 2),
            rgba=_MOTOR_RGBA, collide=False)
    torso = b.link("torso_link", robot.torso_mass, (0, 0, robot.shoulder_height / 2),
                   _box_inertia(robot.torso_mass, (0.06, half_width, 0.1)))
    b.shape(torso, _box((0.06, half_width * 0.8, 0.08)), xyz=(-0.1, 0, robot.shoulder_height),
            collide=False)
    lift = robot.torso_lift
    b.joint(lift.name, "prismatic", "base_link", "torso_link",
            xyz=(robot.torso_offset, 0, robot.base_height),
            axis=lift.axis, limit=(lift.lower, lift.upper, lift.effort, lift.velocity),
            damping=lift.damping)
    for side in ARM_SIDES:
        y = half_width if side == "left" else -half_width
        _add_arm(b, robot, side, "torso_link", (0.0, y, robot.shoulder_height))
    return b.to_string()
