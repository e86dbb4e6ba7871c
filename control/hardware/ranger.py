"""AgileX Ranger Mini 2 base over its own CAN bus (DESIGN §6) as a BaseDevice.

The pure part (frame layouts, motion-mode choice, body velocity of a motion state) is at the
top and shared with the emulator; ``RangerBase`` at the bottom owns the bus and a thread
that sends the motion command at ``rate`` Hz (the base stops by itself when 0x111 stops
coming, so the command must be repeated, not sent on change) and parses the feedback.

All fields are big-endian; speeds are int16 mm/s and 0.001 rad(/s), the odometer int32 mm.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import can
import numpy as np

from control.core.devices import BaseState, base_command
from control.core.safety import Fault
from control.hardware.can_errors import stopping_error

ENABLE_ID = 0x421  # b0 = 0x01: take commands from CAN (not the RC transmitter)
MOTION_ID = 0x111
MODE_ID = 0x141
STATE_ID = 0x211
MOTION_STATE_ID = 0x221
MODE_STATE_ID = 0x291
ODOMETRY_ID = 0x311
# What counts as the base being heard: its own feedback, not any frame on the bus (another
# node's would keep a silent base's feedback looking alive).
FEEDBACK_IDS = frozenset({STATE_ID, MOTION_STATE_ID, MODE_STATE_ID, ODOMETRY_ID})

MAX_SPEED = 1.5  # m/s, the vendor's limit
WHEELBASE = 0.494  # m, front to rear axle (vendor ranger_ros2 parameter for the Mini 2)
TRACK = 0.364  # m, left to right wheel
MAX_ACKERMANN_STEER = 0.6981  # rad (40°), the centre-wheel steering limit
MAX_PARALLEL_STEER = math.pi / 2
EPS = 1e-3  # m/s or rad/s below which a component counts as zero


class BaseFault(RuntimeError):
    """The base stopped answering (or never did): it has been commanded to zero."""


class MotionMode(IntEnum):
    DUAL_ACKERMANN = 0
    PARALLEL = 1  # crab: all four wheels at the same angle
    SPIN = 2  # wheels tangent to a circle around the centre
    PARK = 3  # wheels toed in, brakes the base on a slope


@dataclass(frozen=True)
class Motion:
    """The 0x111 command / 0x221 feedback fields, in SI units."""

    linear: float = 0.0  # m/s along the wheels' heading
    angular: float = 0.0  # rad/s, used in spin mode
    lateral: float = 0.0  # m/s, unused by the Mini 2 (kept zero), part of the frame
    steering: float = 0.0  # rad, centre-wheel angle (Ackermann) or wheel angle (parallel)


@dataclass(frozen=True)
class RangerStatus:
    """0x211: vehicle state (0 normal, 1 e-stop, 2 exception), control mode, battery, errors."""

    vehicle_state: int = 0
    control_mode: int = 0
    battery_voltage: float = 0.0  # V
    error_code: int = 0  # bit field as the vendor documents it


def _clamp(x: float, limit: float) -> float:
    return min(max(x, -limit), limit)


def choose_motion(forward: float, lateral: float, yaw_rate: float
                  ) -> tuple[MotionMode, Motion]:
    """The vendor ROS driver's rule (ranger_ros2 twist callback), in this order:

    - any lateral speed → PARALLEL: the wheels point along (forward, lateral), the speed is
      their norm signed by ``forward`` so that the angle stays within ±90°; the yaw rate is
      dropped (a crab move cannot turn).
    - no lateral and no forward speed but a yaw rate → SPIN on the spot.
    - otherwise → DUAL_ACKERMANN: steering from the turn radius forward / yaw_rate; a yaw
      rate too tight for the steering limit is clipped to it (the base turns wider).

    A zero command stays in DUAL_ACKERMANN with zero speed rather than PARK: parking toes
    the wheels in, and re-steering them on every pause of the operator would jerk the base.
    PARK is for ``RangerBase.stop``.
    """
    if abs(lateral) > EPS:
        if abs(forward) <= EPS:
            return MotionMode.PARALLEL, Motion(abs(lateral), steering=math.copysign(
                MAX_PARALLEL_STEER, lateral))
        speed = math.copysign(math.hypot(forward, lateral), forward)
        return MotionMode.PARALLEL, Motion(speed, steering=math.atan(lateral / forward))
    if abs(forward) <= EPS:
        if abs(yaw_rate) > EPS:
            return MotionMode.SPIN, Motion(angular=yaw_rate)
        return MotionMode.DUAL_ACKERMANN, Motion()
    steering = math.atan(WHEELBASE * yaw_rate / (2.0 * forward))
    return MotionMode.DUAL_ACKERMANN, Motion(forward, steering=_clamp(steering,
                                                                      MAX_ACKERMANN_STEER))


def body_velocity(mode: MotionMode, motion: Motion) -> tuple[float, float, float]:
    """(forward, lateral, yaw rate) that a motion state means in a mode: the inverse of
    ``choose_motion``, used for odometry on the host and for the emulator's kinematics."""
    if mode is MotionMode.PARALLEL:
        return (motion.linear * math.cos(motion.steering),
                motion.linear * math.sin(motion.steering), 0.0)
    if mode is MotionMode.SPIN:
        return 0.0, 0.0, motion.angular
    if mode is MotionMode.DUAL_ACKERMANN:
        return motion.linear, 0.0, 2.0 * motion.linear * math.tan(motion.steering) / WHEELBASE
    return 0.0, 0.0, 0.0


def _int16(x: float, scale: float) -> int:
    return int(_clamp(round(x * scale), 32767))


def pack_motion(motion: Motion) -> bytes:
    return struct.pack(">hhhh", _int16(motion.linear, 1e3), _int16(motion.angular, 1e3),
                       _int16(motion.lateral, 1e3), _int16(motion.steering, 1e3))


def unpack_motion(data: bytes) -> Motion:
    linear, angular, lateral, steering = struct.unpack(">hhhh", data[:8])
    return Motion(linear / 1e3, angular / 1e3, lateral / 1e3, steering / 1e3)


def pack_status(status: RangerStatus) -> bytes:
    return struct.pack(">BBHHxx", status.vehicle_state, status.control_mode,
                       round(status.battery_voltage * 10), status.error_code)


def unpack_status(data: bytes) -> RangerStatus:
    state, control, voltage, error = struct.unpack(">BBHH", data[:6])
    return RangerStatus(state, control, voltage / 10, error)


def pack_odometry(left_mm: int, right_mm: int) -> bytes:
    return struct.pack(">ii", left_mm, right_mm)


def unpack_odometry(data: bytes) -> tuple[int, int]:
    left, right = struct.unpack(">ii", data[:8])
    return left, right


class RangerBase:
    """The Ranger Mini 2 as a BaseDevice.

    ``write`` only stores the command; the sender thread turns it into 0x141 + 0x111 at
    ``rate`` Hz. Pose is integrated from the 0x221 motion feedback in the 0x291 mode (what
    the vendor driver does: 0x311 carries two wheel odometers, not enough for a crab move);
    the odometers are kept in ``odometer_mm``. No feedback for ``feedback_timeout`` latches a
    fault: the command becomes zero and ``read`` raises BaseFault until ``clear_fault``.
    """

    def __init__(self, channel: str, interface: str = "socketcan", *, rate: float = 50.0,
                 feedback_timeout: float = 0.2, command_timeout: float = 0.25,
                 max_speed: float = MAX_SPEED,
                 clock: Callable[[], float] = time.monotonic,
                 wrap_bus: Callable[[can.BusABC], can.BusABC] | None = None) -> None:
        if rate < 50.0:
            raise ValueError(f"the base needs 0x111 at 50 Hz or more, got {rate} Hz")
        if not 0 < max_speed <= MAX_SPEED:
            raise ValueError(f"max_speed must be in (0, {MAX_SPEED}] m/s, got {max_speed}")
        self.channel = channel
        self.period = 1.0 / rate
        self.feedback_timeout = feedback_timeout
        # The sender repeats the last command at ``rate``, which would keep a base driving
        # for a host that stopped writing (a stalled loop, a process winding down): a
        # command older than this goes out as zero, until the next write.
        self.command_timeout = command_timeout
        self._written: float | None = None
        self._max_speed = max_speed
        self._clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._command = (0.0, 0.0, 0.0)
        self._parked = False
        self._fault: str | None = None
        self._pose = np.zeros(3)
        self._velocity = np.zeros(3)
        self._mode = MotionMode.DUAL_ACKERMANN
        self._motion_stamp: float | None = None
        self._heard: float | None = None  # last feedback frame of any kind
        self._started = 0.0
        self.status = RangerStatus()
        self.odometer_mm = (0, 0)
        self.sent = 0  # 0x111 frames sent
        try:
            bus = can.Bus(channel=channel, interface=interface)
        except can.CanError as e:
            raise BaseFault(f"cannot open base CAN bus {interface}:{channel}: {e}") from e
        self._bus = wrap_bus(bus) if wrap_bus is not None else bus  # a CAN log, as on MitMotorBus
        self._thread = threading.Thread(target=self._run, name=f"ranger-{channel}", daemon=True)

    # BaseDevice -----------------------------------------------------------------------

    @property
    def max_speed(self) -> float:
        return self._max_speed

    def read(self) -> BaseState:
        with self._lock:
            if self._fault is not None:
                raise BaseFault(self._fault)
            stamp = self._motion_stamp if self._motion_stamp is not None else -math.inf
            return BaseState(self._pose.copy(), self._velocity.copy(), stamp)

    def write(self, forward: float, lateral: float, yaw_rate: float) -> None:
        cmd = base_command(forward, lateral, yaw_rate, self._max_speed)
        with self._lock:
            self._command = (float(cmd[0]), float(cmd[1]), float(cmd[2]))
            self._parked = False
            self._written = self._clock()

    # Lifecycle ------------------------------------------------------------------------

    def start(self) -> None:
        """Switch the base to CAN command mode and start sending (zero until a write)."""
        self._send(ENABLE_ID, bytes([0x01]) + bytes(7))
        self._started = self._clock()
        self._thread.start()

    def stop(self) -> None:
        """Zero speed and park (brakes on a slope); the sender keeps repeating it."""
        with self._lock:
            self._command = (0.0, 0.0, 0.0)
            self._parked = True

    def clear_fault(self) -> None:
        with self._lock:
            self._fault = None
            self._command = (0.0, 0.0, 0.0)
            self._heard = self._started = self._clock()

    def faults(self) -> list[Fault]:
        """E-stop, exception state and error bits reported by the base, for the safety checks."""
        s = self.status
        out = []
        if s.vehicle_state != 0:
            out.append(Fault("device", self.channel, f"base vehicle state {s.vehicle_state}"))
        if s.error_code:
            out.append(Fault("device", self.channel, f"base error bits 0x{s.error_code:04x}"))
        return out

    @property
    def mode(self) -> MotionMode:
        return self._mode

    def close(self) -> None:
        if self._thread.is_alive():
            self.stop()
            self._stop.set()
            self._thread.join(timeout=1.0)
        self._bus.shutdown()

    def __enter__(self) -> RangerBase:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Internals ------------------------------------------------------------------------

    def _send(self, arbitration_id: int, data: bytes) -> None:
        self._bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                   is_extended_id=False))

    def _run(self) -> None:
        next_send = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            if now >= next_send:
                self._send_command(now)
                next_send += self.period
                if next_send < now:  # fell behind (a stalled host): resume the cadence
                    next_send = now + self.period
            try:
                msg = self._bus.recv(timeout=max(0.0, next_send - self._clock()))
            except can.CanError as e:
                with self._lock:
                    self._fault = f"base CAN receive failed: {e}"
                continue
            if msg is not None and msg.is_error_frame:
                # As on the motor buses: bus-off, error-passive or a transmit timeout, and
                # the base may not hear its commands. Latched until a reset.
                if (why := stopping_error(msg)) is not None:
                    with self._lock:
                        self._fault = self._fault or (
                            f"error frame on base bus {self.channel}: {why} (class "
                            f"0x{msg.arbitration_id:x}): stopped")
            elif msg is not None:
                self._parse(msg, self._clock())

    def _send_command(self, now: float) -> None:
        with self._lock:
            heard = self._heard if self._heard is not None else self._started
            if self._fault is None and now - heard > self.feedback_timeout:
                self._fault = (f"no feedback from the base on {self.channel} for "
                               f"{1e3 * (now - heard):.0f} ms: stopped")
            if self._fault is not None:
                mode, motion = self._mode, Motion()
            elif self._parked:
                mode, motion = MotionMode.PARK, Motion()
            elif self._written is not None and now - self._written > self.command_timeout:
                mode, motion = self._mode, Motion()
            else:
                mode, motion = choose_motion(*self._command)
        try:
            self._send(MODE_ID, bytes([mode]) + bytes(7))
            self._send(MOTION_ID, pack_motion(motion))
            self.sent += 1
        except can.CanError as e:
            with self._lock:
                self._fault = f"base CAN send failed: {e}"

    def _parse(self, msg: can.Message, now: float) -> None:
        data = bytes(msg.data)
        if len(data) < 8 or msg.arbitration_id not in FEEDBACK_IDS:
            return  # not one of the base's feedback frames (all are 8 bytes)
        with self._lock:
            self._heard = now
            if msg.arbitration_id == STATE_ID:
                self.status = unpack_status(data)
            elif msg.arbitration_id == MODE_STATE_ID and data[0] in MotionMode._value2member_map_:
                self._mode = MotionMode(data[0])
            elif msg.arbitration_id == ODOMETRY_ID:
                self.odometer_mm = unpack_odometry(data)
            elif msg.arbitration_id == MOTION_STATE_ID:
                self._integrate(body_velocity(self._mode, unpack_motion(data)), now)

    def _integrate(self, body: tuple[float, float, float], now: float) -> None:
        if self._motion_stamp is not None:
            dt = now - self._motion_stamp
            # Midpoint heading: exact for a constant-curvature arc to second order.
            yaw = self._pose[2] + 0.5 * dt * self._velocity[2]
            c, s = math.cos(yaw), math.sin(yaw)
            vx, vy, wz = self._velocity
            self._pose += dt * np.array([c * vx - s * vy, s * vx + c * vy, wz])
        self._velocity = np.array(body)
        self._motion_stamp = now
