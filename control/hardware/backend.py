"""The hardware backend: devices for the control core from a robot config.

``build_devices`` opens one MitMotorBus per configured bus and groups them into the
follower (arms, grippers, torso in ActionLayout order) and the leader; ``start_emulators``
stands emulated motors and an emulated base behind a config whose interfaces are all
``virtual``, so the whole control process runs with no hardware.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from control.core.devices import JointState, MotorCommand
from control.core.safety import Fault
from control.hardware.bus import (
    BusStats,
    MitMotorBus,
    MotorSpec,
    exchange_buses,
    flush_buses,
    write_buses,
)
from control.hardware.config import (
    BusConfig,
    ConfigError,
    RobotConfig,
    description_limits,
    follower_joints,
    leader_joints,
    motor_position,
)
from control.hardware.emulator import EmulatedMotor, MotorEmulator, Physics
from control.hardware.ranger import RangerBase
from control.hardware.ranger_emulator import RangerEmulator

BusWrapper = Callable[[can.BusABC, str], can.BusABC]  # (bus, bus name) -> logged bus


class JointGroup:
    """Several motor buses as one JointDevice, in a given joint order.

    ``write`` sends every bus's commands, a frame per bus in turn (``write_buses``), before
    ``read`` collects any reply, so the buses work in parallel and a cycle costs one bus's
    time, not the sum. Each joint's ``ratio`` (joint unit per motor rad: a gripper rack,
    the torso drum) is applied here, so the buses and the motors work in radians.
    """

    def __init__(self, buses: Sequence[MitMotorBus], ratios: Sequence[Sequence[float]],
                 order: Sequence[str]) -> None:
        self.buses = tuple(buses)
        names = [n for b in self.buses for n in b.joint_names]
        missing = sorted(set(order) - set(names))
        if missing:
            raise ValueError(f"no bus drives {', '.join(missing)}")
        self._names = tuple(order)
        # Concatenated bus order -> device order, and where each bus's slice starts.
        self._perm = np.array([names.index(n) for n in order])
        self._slices = np.cumsum([0] + [len(b.joint_names) for b in self.buses])
        ratio = np.concatenate([np.asarray(r, float) for r in ratios])
        self._ratio = ratio[self._perm]
        self.last_command: MotorCommand | None = None  # what the motors were last told

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    def write(self, command: MotorCommand) -> None:
        if len(command) != len(self._names):
            raise ValueError(f"{len(command)} commands for {len(self._names)} joints")
        self.last_command = command
        r = self._ratio
        fields = [command.position / r, command.velocity / r, command.kp * r * r,
                  command.kd * r * r, command.torque * r]
        bus_order = [np.empty(len(self._perm)) for _ in fields]
        for out, value in zip(bus_order, fields, strict=True):
            out[self._perm] = value
        write_buses([(bus, MotorCommand(*(f[lo:hi] for f in bus_order))) for bus, lo, hi
                     in zip(self.buses, self._slices[:-1], self._slices[1:], strict=True)])

    def read(self) -> JointState:
        # Pipelined buses send what the last write kept, a frame per bus in turn, before any
        # of them closes its exchange; the others collect their replies as ever.
        flush_buses(self.buses)
        return self._join([bus.state() if bus.pipelined else bus.read() for bus in self.buses])

    def exchange(self) -> JointState:
        """The replies to the last write, waited for on every bus (MitMotorBus.exchange)."""
        exchange_buses(self.buses)
        return self.state()

    def state(self) -> JointState:
        return self._join([bus.state() for bus in self.buses])

    def _join(self, states: Sequence[JointState]) -> JointState:
        p, v, t = (np.concatenate([getattr(s, f) for s in states])[self._perm]
                   for f in ("position", "velocity", "torque"))
        r = self._ratio
        return JointState(p * r, v * r, t / r, min(s.stamp for s in states))

    def enable(self) -> None:
        for bus in self.buses:
            bus.enable()

    def disable(self) -> None:
        """Every bus, each on its own: one that fails must not leave the others' motors in
        motor mode. The first error is raised after."""
        errors = []
        for bus in self.buses:
            try:
                bus.disable()
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def faults(self) -> list[Fault]:
        return [f for bus in self.buses for f in bus.faults()]

    def clear_fault(self) -> None:
        for bus in self.buses:
            bus.clear_fault()

    @property
    def stats(self) -> BusStats:
        total = BusStats()
        for bus in self.buses:
            for key in ("cycles", "missing", "late", "rejected"):
                setattr(total, key, getattr(total, key) + getattr(bus.stats, key))
        return total

    def close(self) -> None:
        for bus in self.buses:
            bus.close()


def open_bus(bus: BusConfig, *, reply_timeout: float = 0.003, enable_timeout: float = 0.05,
             wrap: BusWrapper | None = None) -> MitMotorBus:
    specs = [MotorSpec(m.id, m.model, m.joint, m.direction, m.zero_offset) for m in bus.motors]
    described = description_limits()[bus.role]
    limits = {}
    for m in bus.motors:
        joint_limits = m.limits or ((described[m.joint].lower, described[m.joint].upper)
                                    if m.joint in described else None)
        if joint_limits is not None:  # the bus checks in motor radians (before the ratio)
            limits[m.joint] = (joint_limits[0] / m.ratio, joint_limits[1] / m.ratio)
    return MitMotorBus(bus.channel, bus.interface, specs, master_id=bus.master_id,
                       reply_timeout=reply_timeout, enable_timeout=enable_timeout,
                       joint_limits=limits, pipelined=bus.pipelined,
                       wrap_bus=None if wrap is None else (lambda b: wrap(b, bus.name)))


def build_devices(config: RobotConfig, *, reply_timeout: float = 0.003,
                  enable_timeout: float = 0.05, wrap: BusWrapper | None = None
                  ) -> tuple[JointGroup, JointGroup, RangerBase]:
    """(follower, leader, base), opened but not enabled: ``enable()`` the joint groups and
    ``start()`` the base when the control process is ready to drive them."""
    if config.base is None:
        raise ConfigError("base: the hardware backend needs the [base] table")
    opened: list[MitMotorBus] = []
    try:
        groups = []
        for role, order in (("follower", follower_joints()), ("leader", leader_joints())):
            buses = config.role(role)
            for b in buses:
                opened.append(open_bus(b, reply_timeout=reply_timeout,
                                       enable_timeout=enable_timeout, wrap=wrap))
            group_buses = opened[-len(buses):]
            groups.append(JointGroup(group_buses, [[m.ratio for m in b.motors] for b in buses],
                                     order))
        c = config.base
        base = RangerBase(c.channel, c.interface, rate=c.rate,
                          feedback_timeout=c.feedback_timeout, max_speed=c.max_speed,
                          wrap_bus=None if wrap is None else (lambda b: wrap(b, "base")))
    except Exception:
        for bus in opened:
            bus.close()
        raise
    return groups[0], groups[1], base


@dataclass
class Emulators:
    motors: dict[str, MotorEmulator] = field(default_factory=dict)  # by bus name
    base: RangerEmulator | None = None

    def stop(self) -> None:
        for emulator in self.motors.values():
            emulator.stop()
        if self.base is not None:
            self.base.stop()

    def __enter__(self) -> Emulators:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_emulators(config: RobotConfig, *, timing: bool = False,
                    worst_case_stuffing: bool = False,
                    physics: Callable[[BusConfig], Physics] | None = None) -> Emulators:
    """Emulated motors on every bus and an emulated base, for a config whose interfaces are
    all ``virtual``. Each motor starts where its joint reads zero (or just inside the nearest
    limit), so that ``enable``'s range check passes as it would on a calibrated arm at rest.
    ``timing`` turns on the emulators' bus timing model at each bus's bitrate; ``physics``
    gives each bus's motors a simulator to stand behind them instead of their own inertia."""
    interfaces = [(f"bus[{b.name}].interface", b.interface) for b in config.buses]
    if config.base is not None:
        interfaces.append(("base.interface", config.base.interface))
    for key, interface in interfaces:
        if interface != "virtual":
            raise ConfigError(f"{key}: emulators need the virtual interface, not {interface!r}")
    described = description_limits()
    emulators = Emulators()
    try:
        for b in config.buses:
            motors = []
            for m in b.motors:
                lo, hi = m.limits or ((described[b.role][m.joint].lower,
                                       described[b.role][m.joint].upper))
                # 1 % inside the limits: a reading one LSB below a limit would fail enable.
                margin = 0.01 * (hi - lo)
                motors.append(EmulatedMotor(m.id, m.model, angle=motor_position(
                    m, min(max(0.0, lo + margin), hi - margin))))
            emulators.motors[b.name] = MotorEmulator(
                b.channel, motors, master_id=b.master_id,
                bitrate=float(b.bitrate) if timing else None,
                worst_case_stuffing=worst_case_stuffing,
                physics=None if physics is None else physics(b))
            emulators.motors[b.name].start()
        if config.base is not None:
            emulators.base = RangerEmulator(config.base.channel)
            emulators.base.start()
    except Exception:
        emulators.stop()
        raise
    return emulators
