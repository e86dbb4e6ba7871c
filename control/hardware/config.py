"""The robot's hardware configuration: a TOML file read with tomllib, written back with
tomlkit so that calibration keeps the operator's comments and layout.

Layout (see config/robocopilot.example.toml)::

    [[bus]]          name, role (follower | leader), interface, channel, bitrate, master_id,
                     pipelined (send a cycle's commands at the next read: the bus limit,
                     for one cycle more latency; control.hardware.bus)
      [[bus.motor]]  id, joint, model (table name or inline table of ranges), direction,
                     zero_offset (motor rad at the joint's zero), ratio (joint unit per motor
                     rad: 1 for a direct joint, m/rad for gripper and torso), limits [lo, hi]
    [base]           interface, channel, bitrate, rate, feedback_timeout, max_speed
    [[camera]]       name, kind (realsense | uvc | synthetic), serial | device, size, fps

Every error names the offending key, e.g. ``bus[left_arm].motor[3].model``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import tomlkit

from control.hardware.mit import MitError, MotorModel, model_from_config, model_named
from control.hardware.ranger import MAX_SPEED
from control.robot.description import JointLimit, RobotDescription, follower, leader

ROLES = ("follower", "leader")
CAMERA_KINDS = ("realsense", "uvc", "synthetic")
_BUS_KEYS = {"name", "role", "interface", "channel", "bitrate", "master_id", "pipelined",
             "motor"}
_MOTOR_KEYS = {"id", "joint", "model", "direction", "zero_offset", "ratio", "limits"}
_BASE_KEYS = {"interface", "channel", "bitrate", "rate", "feedback_timeout", "max_speed"}
_CAMERA_KEYS = {"name", "kind", "serial", "device", "size", "fps"}


class ConfigError(ValueError):
    """The configuration is invalid; the message starts with the offending key."""


@dataclass(frozen=True)
class MotorConfig:
    id: int
    joint: str
    model: MotorModel
    direction: int = 1
    zero_offset: float = 0.0
    ratio: float = 1.0
    limits: tuple[float, float] | None = None  # joint units; None: the robot description's


@dataclass(frozen=True)
class BusConfig:
    name: str
    role: str
    interface: str
    channel: str
    bitrate: int
    motors: tuple[MotorConfig, ...]
    master_id: int = 0
    pipelined: bool = False


@dataclass(frozen=True)
class BaseConfig:
    interface: str
    channel: str
    bitrate: int = 500_000
    rate: float = 50.0
    feedback_timeout: float = 0.2
    max_speed: float = MAX_SPEED


@dataclass(frozen=True)
class CameraConfig:
    name: str
    kind: str
    size: tuple[int, int]  # height, width
    fps: float
    serial: str | None = None
    device: str | None = None


@dataclass(frozen=True)
class RobotConfig:
    buses: tuple[BusConfig, ...]
    base: BaseConfig | None
    cameras: tuple[CameraConfig, ...]

    def role(self, role: str) -> tuple[BusConfig, ...]:
        return tuple(b for b in self.buses if b.role == role)


def as_virtual(config: RobotConfig, tag: str) -> RobotConfig:
    """The same robot on python-can's virtual interface, channels renamed ``{channel}-{tag}``
    so that concurrent runs (tests under pytest -n, a benchmark) never hear each other."""
    buses = tuple(replace(b, interface="virtual", channel=f"{b.channel}-{tag}")
                  for b in config.buses)
    base = (None if config.base is None else
            replace(config.base, interface="virtual", channel=f"{config.base.channel}-{tag}"))
    return replace(config, buses=buses, base=base)


def follower_joints(robot: RobotDescription | None = None) -> tuple[str, ...]:
    """The follower's motor joints in ActionLayout order: arms, grippers, torso (no base)."""
    robot = robot or follower()
    base = {b.name for b in robot.base or ()}
    return tuple(n for n in robot.actuated_joint_names if n not in base)


def leader_joints() -> tuple[str, ...]:
    return tuple(leader().actuated_joint_names)


def description_limits() -> dict[str, dict[str, JointLimit]]:
    return {"follower": follower().joint_limits(), "leader": leader().joint_limits()}


def load_config(path: str | Path) -> RobotConfig:
    try:
        with open(path, "rb") as f:
            values = tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return parse_config(values)


def parse_config(values: Mapping[str, Any]) -> RobotConfig:
    _no_unknown(values, {"bus", "base", "camera"}, "")
    raw_buses = _list_of_tables(values.get("bus", []), "bus")
    limits = description_limits()
    known = {"follower": set(follower_joints()), "leader": set(leader_joints())}
    buses: list[BusConfig] = []
    seen_channels: dict[tuple[str, str], str] = {}
    joints: dict[str, dict[str, str]] = {r: {} for r in ROLES}
    for i, raw in enumerate(raw_buses):
        bus = _bus(raw, f"bus[{i}]", limits)
        key = f"bus[{bus.name}]"
        if any(b.name == bus.name for b in buses):
            raise ConfigError(f"{key}.name: bus {bus.name!r} is named twice")
        other = seen_channels.get((bus.interface, bus.channel))
        if other is not None:
            raise ConfigError(f"{key}.channel: {bus.interface}:{bus.channel} is already "
                              f"bus {other!r}")
        seen_channels[(bus.interface, bus.channel)] = bus.name
        for m in bus.motors:
            mkey = f"{key}.motor[{m.id}].joint"
            if m.joint not in known[bus.role]:
                raise ConfigError(f"{mkey}: {m.joint!r} is not a {bus.role} joint; known: "
                                  f"{', '.join(sorted(known[bus.role]))}")
            if m.joint in joints[bus.role]:
                raise ConfigError(f"{mkey}: joint {m.joint!r} is named twice (also on bus "
                                  f"{joints[bus.role][m.joint]!r})")
            joints[bus.role][m.joint] = bus.name
        buses.append(bus)
    for role in ROLES:
        missing = sorted(known[role] - set(joints[role]))
        if missing:
            raise ConfigError(f"bus: the {role} lacks motors for {', '.join(missing)}")
    base = _base(values["base"]) if "base" in values else None
    cameras: list[CameraConfig] = []
    for i, raw in enumerate(_list_of_tables(values.get("camera", []), "camera")):
        camera = _camera(raw, f"camera[{i}]")
        if any(c.name == camera.name for c in cameras):
            raise ConfigError(f"camera[{camera.name}].name: camera named twice")
        cameras.append(camera)
    return RobotConfig(tuple(buses), base, tuple(cameras))


def write_calibration(path: str | Path,
                      calibration: Mapping[tuple[str, int], tuple[float, int]]) -> None:
    """Set zero_offset and direction of motors ``(bus name, motor id)`` in the file,
    keeping everything else (comments, order, formatting) as it was."""
    path = Path(path)
    doc = tomlkit.parse(path.read_text())
    found = set()
    for bus in doc.get("bus", []):
        for motor in bus.get("motor", []):
            key = (str(bus["name"]), int(motor["id"]))
            if key in calibration:
                offset, direction = calibration[key]
                motor["zero_offset"] = round(float(offset), 6)
                motor["direction"] = int(direction)
                found.add(key)
    missing = set(calibration) - found
    if missing:
        raise ConfigError(f"bus: no motor {sorted(missing)} in {path}")
    text = tomlkit.dumps(doc)
    parse_config(tomllib.loads(text))  # never write a file that would not load back
    path.write_text(text)


# Parsing helpers ----------------------------------------------------------------------


def _no_unknown(values: Mapping[str, Any], allowed: set[str], key: str) -> None:
    unknown = sorted(set(values) - allowed)
    if unknown:
        where = f"{key}." if key else ""
        raise ConfigError(f"{where}{unknown[0]}: unknown key (allowed: "
                          f"{', '.join(sorted(allowed))})")


def _list_of_tables(value: Any, key: str) -> list[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        raise ConfigError(f"{key}: expected an array of tables ([[{key}]])")
    return value


def _get(values: Mapping[str, Any], name: str, kind: type | tuple[type, ...], key: str,
         default: Any = ...) -> Any:
    if name not in values:
        if default is ...:
            raise ConfigError(f"{key}.{name}: missing")
        return default
    value = values[name]
    # bool is an int in Python; a `true` where a number belongs is a typo, not a 1.
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise ConfigError(f"{key}.{name}: expected {_kind_name(kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise ConfigError(f"{key}.{name}: expected {_kind_name(kind)}, got {value!r}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join({int: "an integer", float: "a number", str: "a string",
                        list: "an array", dict: "a table", bool: "true or false"
                        }.get(k, k.__name__) for k in kinds)


def _bus(raw: Mapping[str, Any], key: str, limits: dict[str, dict[str, JointLimit]]
         ) -> BusConfig:
    name = _get(raw, "name", str, key)
    key = f"bus[{name}]"
    _no_unknown(raw, _BUS_KEYS, key)
    role = _get(raw, "role", str, key)
    if role not in ROLES:
        raise ConfigError(f"{key}.role: {role!r} is not one of {', '.join(ROLES)}")
    bitrate = _get(raw, "bitrate", int, key, 1_000_000)
    if bitrate <= 0:
        raise ConfigError(f"{key}.bitrate: must be positive, got {bitrate}")
    master_id = _get(raw, "master_id", int, key, 0)
    pipelined = _get(raw, "pipelined", bool, key, False)
    motors: list[MotorConfig] = []
    for raw_motor in _list_of_tables(raw.get("motor", []), f"{key}.motor"):
        motor = _motor(raw_motor, key, limits[role])
        if any(m.id == motor.id for m in motors):
            raise ConfigError(f"{key}.motor[{motor.id}].id: duplicate motor id {motor.id} "
                              "on this bus")
        if motor.id == master_id:
            raise ConfigError(f"{key}.motor[{motor.id}].id: the master id {master_id} answers"
                              " for every motor; a motor cannot have it")
        motors.append(motor)
    if not motors:
        raise ConfigError(f"{key}.motor: a bus needs at least one motor")
    return BusConfig(name, role, _get(raw, "interface", str, key),
                     str(_get(raw, "channel", (str, int), key)), bitrate, tuple(motors),
                     master_id, pipelined)


def _motor(raw: Mapping[str, Any], bus_key: str, limits: Mapping[str, JointLimit]
           ) -> MotorConfig:
    motor_id = _get(raw, "id", int, f"{bus_key}.motor[?]")
    key = f"{bus_key}.motor[{motor_id}]"
    _no_unknown(raw, _MOTOR_KEYS, key)
    if not 0 <= motor_id <= 0x7FF:
        raise ConfigError(f"{key}.id: {motor_id} is not an 11-bit CAN id")
    joint = _get(raw, "joint", str, key)
    model_value = _get(raw, "model", (str, dict), key)
    try:
        model = (model_named(model_value) if isinstance(model_value, str)
                 else model_from_config(model_value))
    except (MitError, TypeError, ValueError) as e:
        raise ConfigError(f"{key}.model: {e}") from None
    direction = _get(raw, "direction", int, key, 1)
    if direction not in (1, -1):
        raise ConfigError(f"{key}.direction: must be 1 or -1, got {direction}")
    offset = float(_get(raw, "zero_offset", (int, float), key, 0.0))
    ratio = float(_get(raw, "ratio", (int, float), key, 1.0))
    if not (math.isfinite(ratio) and ratio > 0):
        raise ConfigError(f"{key}.ratio: must be a positive number, got {ratio}")
    if not model.position.low <= offset <= model.position.high:
        raise ConfigError(f"{key}.zero_offset: {offset} is outside the model's position "
                          f"range [{model.position.low}, {model.position.high}]")
    motor = MotorConfig(motor_id, joint, model, direction, offset, ratio)
    if "limits" in raw:
        value = _get(raw, "limits", list, key)
        if (len(value) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                       for v in value) or not value[0] < value[1]):
            raise ConfigError(f"{key}.limits: expected [lower, upper] with lower < upper, "
                              f"got {value!r}")
        joint_range = (float(value[0]), float(value[1]))
        motor = MotorConfig(motor_id, joint, model, direction, offset, ratio, joint_range)
        _check_in_range(motor, joint_range, f"{key}.limits")
    elif joint in limits:
        _check_in_range(motor, (limits[joint].lower, limits[joint].upper),
                        f"{key}.ratio (the description's limits of {joint})")
    return motor


def motor_position(motor: MotorConfig, joint_position: float) -> float:
    """The motor's own reading (rad) at a joint position: the inverse of the bus mapping."""
    return motor.direction * joint_position / motor.ratio + motor.zero_offset


def _check_in_range(motor: MotorConfig, limits: Sequence[float], key: str) -> None:
    span = motor.model.position
    ends = [motor_position(motor, x) for x in limits]
    if not all(span.low <= e <= span.high for e in ends):
        raise ConfigError(f"{key}: joint range [{limits[0]}, {limits[1]}] needs motor "
                          f"positions [{min(ends):.3f}, {max(ends):.3f}] rad, outside "
                          f"{motor.model.name}'s range [{span.low}, {span.high}]")


def _base(raw: Any) -> BaseConfig:
    if not isinstance(raw, Mapping):
        raise ConfigError("base: expected a table ([base])")
    _no_unknown(raw, _BASE_KEYS, "base")
    rate = float(_get(raw, "rate", (int, float), "base", 50.0))
    if rate < 50.0:
        raise ConfigError(f"base.rate: the base needs 0x111 at 50 Hz or more, got {rate}")
    speed = float(_get(raw, "max_speed", (int, float), "base", MAX_SPEED))
    if not 0 < speed <= MAX_SPEED:
        raise ConfigError(f"base.max_speed: must be in (0, {MAX_SPEED}] m/s, got {speed}")
    timeout = float(_get(raw, "feedback_timeout", (int, float), "base", 0.2))
    if timeout <= 0:
        raise ConfigError(f"base.feedback_timeout: must be positive, got {timeout}")
    return BaseConfig(_get(raw, "interface", str, "base"),
                      str(_get(raw, "channel", (str, int), "base")),
                      _get(raw, "bitrate", int, "base", 500_000), rate, timeout, speed)


def _camera(raw: Mapping[str, Any], key: str) -> CameraConfig:
    name = _get(raw, "name", str, key)
    key = f"camera[{name}]"
    _no_unknown(raw, _CAMERA_KEYS, key)
    kind = _get(raw, "kind", str, key)
    if kind not in CAMERA_KINDS:
        raise ConfigError(f"{key}.kind: {kind!r} is not one of {', '.join(CAMERA_KINDS)}")
    serial = _get(raw, "serial", str, key, None)
    device = _get(raw, "device", (str, int), key, None)
    if kind == "realsense" and serial is None:
        raise ConfigError(f"{key}.serial: a RealSense camera needs its serial number")
    if kind == "uvc" and device is None:
        raise ConfigError(f"{key}.device: a UVC camera needs a device (/dev/videoN or index)")
    size = _get(raw, "size", list, key)
    if (len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                  for v in size)):
        raise ConfigError(f"{key}.size: expected [height, width] in pixels, got {size!r}")
    fps = float(_get(raw, "fps", (int, float), key, 30.0))
    if fps <= 0:
        raise ConfigError(f"{key}.fps: must be positive, got {fps}")
    return CameraConfig(name, kind, (size[0], size[1]), fps, serial,
                        None if device is None else str(device))
