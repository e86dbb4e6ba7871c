"""The RoboCopilot robot as data: the single source of truth for MuJoCo, Pinocchio and Viser.

Numbers come from the paper's appendix (robot spec table, actuator table, leader device) and
DESIGN §4. Everything that renders a model (URDF, MuJoCo extras) reads these dataclasses;
nothing else states a length, a mass or a limit.

Conventions
- Arm zero pose: the arm points straight along -z of its shoulder mount frame.
- Each shoulder mount is the torso frame rolled by ±45° about x (the forward axis), so that
  the first two joints share the gravity load (paper: "mounted at a 45 degree angle").
- Joint axes are the same in both mount frames; the right mount is the mirror placement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

ARM_SIDES = ("left", "right")


@dataclass(frozen=True)
class Actuator:
    """A mini-cheetah style QDD module (paper actuator table)."""

    name: str
    peak_torque: float  # N·m at the output
    gear_ratio: float
    rotor_inertia: float  # kg·m² at the motor side; reflected inertia = rotor * gear²
    max_velocity: float  # rad/s at the output

    @property
    def armature(self) -> float:
        """Reflected rotor inertia seen at the joint (kg·m²)."""
        return self.rotor_inertia * self.gear_ratio**2


QDD_20NM = Actuator("qdd_20nm_9to1", peak_torque=20.0, gear_ratio=9.0, rotor_inertia=6.0e-5,
                    max_velocity=12.0)
QDD_12NM = Actuator("qdd_12nm_40to1", peak_torque=12.0, gear_ratio=40.0, rotor_inertia=2.0e-6,
                    max_velocity=6.0)
QDD_3NM = Actuator("qdd_3nm_10to1", peak_torque=3.0, gear_ratio=10.0, rotor_inertia=4.0e-6,
                   max_velocity=20.0)


@dataclass(frozen=True)
class ArmJoint:
    """One revolute joint of an arm and the link it moves."""

    suffix: str  # joint name is f"{side}_{suffix}"
    axis: tuple[float, float, float]
    lower: float
    upper: float
    actuator: Actuator
    offset: float  # distance along -z from the previous joint to this one (m)
    link_mass: float  # mass of the link this joint moves, up to the next joint (kg)
    link_com: float  # centre of mass of that link along -z from this joint (m)
    link_radius: float  # radius of the cylinder that stands for the link (m)
    damping: float = 0.05  # viscous friction of the QDD transmission (N·m·s/rad)


@dataclass(frozen=True)
class Gripper:
    """Parallel-jaw gripper: one actuated finger joint, the other finger mimics it."""

    flange_offset: float  # last wrist joint to gripper base (m)
    palm_mass: float  # gripper body with its QDD (kg)
    palm_size: tuple[float, float, float]  # box half-extents (m)
    finger_stroke: float  # travel of each finger (m); 0 = closed
    finger_length: float  # (m)
    finger_mass: float  # (kg)
    tcp_offset: float  # flange to the grasp point between the fingertips (m)
    grip_force: float  # N, continuous (paper: 25 N)
    max_speed: float  # finger speed (m/s): full stroke in well under 1 s
    finger_width: float = 0.024  # across the closing direction (m)
    finger_thickness: float = 0.012  # along the closing direction (m)


@dataclass(frozen=True)
class ArmDescription:
    joints: tuple[ArmJoint, ...]
    gripper: Gripper | None  # the leader has a handle instead of a gripper
    handle_mass: float = 0.0  # leader only: Quest controller at the end (kg)

    @property
    def reach(self) -> float:
        """Shoulder to flange with the arm straight (m)."""
        flange = self.gripper.flange_offset if self.gripper else 0.0
        return sum(j.offset for j in self.joints[1:]) + flange

    @property
    def mass(self) -> float:
        grip = 0.0
        if self.gripper is not None:
            grip = self.gripper.palm_mass + 2 * self.gripper.finger_mass
        return sum(j.link_mass for j in self.joints) + grip + self.handle_mass


@dataclass(frozen=True)
class PrismaticAxis:
    name: str
    axis: tuple[float, float, float]
    lower: float
    upper: float
    effort: float
    velocity: float
    damping: float


@dataclass(frozen=True)
class JointLimit:
    lower: float
    upper: float
    effort: float  # N·m, or N for prismatic joints
    velocity: float  # rad/s or m/s


@dataclass(frozen=True)
class Camera:
    """A wrist camera fixed to the gripper body (RealSense D405 on hardware)."""

    name: str
    side: str
    position: tuple[float, float, float]  # in the gripper-base frame (m)
    fovy: float  # degrees


@dataclass(frozen=True)
class RobotDescription:
    name: str
    arm: ArmDescription
    shoulder_width: float  # distance between the two shoulder points (m)
    mount_roll: float  # rad, left mount; the right mount uses -mount_roll
    shoulder_height: float  # shoulder above the torso origin (m)
    torso_mass: float
    torso_offset: float = 0.0  # gantry ahead of the base centre (m)
    # Follower only. The gantry runs from below the base top (the torso rides ahead of the
    # base, so the hands reach the floor) to table height and above.
    torso_lift: PrismaticAxis | None = None
    base: tuple[PrismaticAxis, PrismaticAxis, PrismaticAxis] | None = None  # x, y, yaw
    base_mass: float = 0.0
    base_size: tuple[float, float, float] = (0.0, 0.0, 0.0)  # half extents
    base_height: float = 0.0  # gantry foot above the floor (m)
    cameras: tuple[Camera, ...] = field(default_factory=tuple)

    def arm_joint_names(self, side: str) -> list[str]:
        return [f"{side}_{j.suffix}" for j in self.arm.joints]

    def gripper_joint_name(self, side: str) -> str:
        return f"{side}_gripper"

    @property
    def actuated_joint_names(self) -> list[str]:
        """The command/state order used everywhere: arms, grippers, torso, base."""
        names = self.arm_joint_names("left") + self.arm_joint_names("right")
        if self.arm.gripper is not None:
            names += [self.gripper_joint_name(s) for s in ARM_SIDES]
        if self.torso_lift is not None:
            names.append(self.torso_lift.name)
        if self.base is not None:
            names += [b.name for b in self.base]
        return names

    def tcp_frame(self, side: str) -> str:
        return f"{side}_tcp"

    def joint_limits(self) -> dict[str, JointLimit]:
        """Limits of every actuated joint, in `actuated_joint_names` order."""
        limits: dict[str, JointLimit] = {}
        for side in ARM_SIDES:
            for name, j in zip(self.arm_joint_names(side), self.arm.joints, strict=True):
                limits[name] = JointLimit(j.lower, j.upper, j.actuator.peak_torque,
                                          j.actuator.max_velocity)
        if self.arm.gripper is not None:
            g = self.arm.gripper
            for side in ARM_SIDES:
                limits[self.gripper_joint_name(side)] = JointLimit(
                    0.0, g.finger_stroke, g.grip_force, g.max_speed)
        for axis in ([self.torso_lift] if self.torso_lift else []) + list(self.base or ()):
            limits[axis.name] = JointLimit(axis.lower, axis.upper, axis.effort, axis.velocity)
        return {name: limits[name] for name in self.actuated_joint_names}


def _arm_joints(scale_upper: float, scale_lower: float, wrist_spacing: float,
                masses: tuple[float, ...], radius_scale: float) -> tuple[ArmJoint, ...]:
    """Seven joints shoulder to wrist: pitch, roll, upper-arm rotate, elbow, lower-arm rotate,
    wrist yaw, wrist pitch. ``scale_upper`` is shoulder→elbow, ``scale_lower`` elbow→wrist
    pitch (including the unscaled joint 6–7 spacing, as the paper's lower arm length does)."""
    y, x, z = (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    forearm = scale_lower - wrist_spacing
    upper_rot = 0.06 * radius_scale  # j3 sits a little below the shoulder
    r = radius_scale
    return (
        ArmJoint("shoulder_pitch", y, -3.1, 1.2, QDD_20NM, 0.0, masses[0], 0.0, 0.045 * r),
        ArmJoint("shoulder_roll", x, -1.8, 1.8, QDD_20NM, 0.0, masses[1], 0.03, 0.045 * r),
        ArmJoint("upper_arm_rotate", z, -3.0, 3.0, QDD_12NM, upper_rot, masses[2],
                 (scale_upper - upper_rot) * 0.5, 0.035 * r),
        ArmJoint("elbow", y, -2.6, 0.0, QDD_12NM, scale_upper - upper_rot, masses[3], 0.06,
                 0.035 * r),
        ArmJoint("lower_arm_rotate", z, -3.0, 3.0, QDD_3NM, 0.06, masses[4],
                 (forearm - 0.06) * 0.5, 0.03 * r),
        ArmJoint("wrist_yaw", x, -2.2, 2.2, QDD_3NM, forearm - 0.06, masses[5],
                 wrist_spacing * 0.5, 0.028 * r),
        ArmJoint("wrist_pitch", y, -2.2, 2.2, QDD_3NM, wrist_spacing, masses[6], 0.015,
                 0.028 * r),
    )


FOLLOWER_UPPER_ARM = 0.279
FOLLOWER_LOWER_ARM = 0.252
WRIST_SPACING = 0.060  # joint 6 to 7, not scaled on the leader (motor diameter 57 mm)
FLANGE_OFFSET = 0.041  # reach 572 mm = 279 + 252 + 41
LEADER_SCALE = 0.7
LEADER_UPPER_ARM = 0.195
LEADER_LOWER_ARM = 0.191

# Per-link masses (kg). The two 20 N·m shoulder modules dominate and sit at the shoulder,
# which is what lets a 4.6 kg arm hold 1.5 kg at full reach within the shoulder rating.
FOLLOWER_LINK_MASSES = (1.10, 1.10, 0.55, 0.45, 0.35, 0.25, 0.20)  # + gripper 0.60 = 4.6
LEADER_LINK_MASSES = (0.60, 0.60, 0.30, 0.30, 0.20, 0.15, 0.15)  # + handle 0.30 = 2.6

FOLLOWER_GRIPPER = Gripper(
    flange_offset=FLANGE_OFFSET,
    palm_mass=0.44,
    palm_size=(0.045, 0.06, 0.025),
    finger_stroke=0.045,
    finger_length=0.075,
    finger_mass=0.08,
    tcp_offset=0.11,
    grip_force=25.0,
    max_speed=0.12,
)


def follower() -> RobotDescription:
    arm = ArmDescription(
        joints=_arm_joints(FOLLOWER_UPPER_ARM, FOLLOWER_LOWER_ARM, WRIST_SPACING,
                           FOLLOWER_LINK_MASSES, 1.0),
        gripper=FOLLOWER_GRIPPER,
    )
    return RobotDescription(
        name="robocopilot",
        arm=arm,
        shoulder_width=0.36,
        mount_roll=math.radians(45.0),
        shoulder_height=0.30,
        torso_mass=6.0,
        torso_offset=0.26,
        torso_lift=PrismaticAxis("torso_lift", (0.0, 0.0, 1.0), -0.20, 0.60, 400.0, 0.25, 200.0),
        base=(
            PrismaticAxis("base_x", (1.0, 0.0, 0.0), -50.0, 50.0, 800.0, 1.5, 0.0),
            PrismaticAxis("base_y", (0.0, 1.0, 0.0), -50.0, 50.0, 800.0, 1.5, 0.0),
            PrismaticAxis("base_yaw", (0.0, 0.0, 1.0), -math.pi * 64, math.pi * 64, 400.0,
                          2.0, 0.0),
        ),
        base_mass=60.0,
        base_size=(0.37, 0.25, 0.17),
        base_height=0.34,
        cameras=tuple(
            Camera(f"{side}_wrist", side, (0.06, 0.0, -0.01), 58.0) for side in ARM_SIDES
        ),
    )


def leader() -> RobotDescription:
    """The teleoperation device: 70 % kinematic replica, same motors, handle instead of a
    gripper (the Quest trigger commands the gripper), on a fixed stand."""
    arm = ArmDescription(
        joints=_arm_joints(LEADER_UPPER_ARM, LEADER_LOWER_ARM, WRIST_SPACING,
                           LEADER_LINK_MASSES, 0.8),
        gripper=None,
        handle_mass=0.30,
    )
    return RobotDescription(
        name="robocopilot_leader",
        arm=arm,
        shoulder_width=0.36 * LEADER_SCALE,
        mount_roll=math.radians(45.0),
        shoulder_height=0.40,
        torso_mass=3.0,
    )
