"""CAN logs in candump's log format, and their decoding into physical units.

A line is ``(1699999999.123456) can0 001#FFFFFFFFFFFFFFFC``: seconds since the epoch, the
channel, the id in 3 hex digits (8 for extended ids, with the error flag 0x20000000 on
error frames) and the data in hex; ``#R`` is a remote frame. Logs written here read
back with can-utils (``canplayer``, ``log2asc``) and vice versa.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import IO, Any

import can

from control.hardware import ranger
from control.hardware.config import RobotConfig
from control.hardware.mit import (
    MitError,
    MotorModel,
    model_named,
    special_kind,
    unpack_command,
    unpack_reply,
)

CAN_ERR_FLAG = 0x20000000
_LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
                   r"(R|(?:[0-9A-Fa-f]{2}){0,8})$")


class LogError(ValueError):
    """A line that is not a candump log line, or a frame the configuration cannot decode."""


@dataclass(frozen=True)
class LoggedFrame:
    timestamp: float
    channel: str
    message: can.Message


def format_line(msg: can.Message, channel: str, timestamp: float | None = None) -> str:
    stamp = msg.timestamp if timestamp is None else timestamp
    if msg.is_error_frame:
        can_id = f"{CAN_ERR_FLAG | msg.arbitration_id:08X}"
    elif msg.is_extended_id:
        can_id = f"{msg.arbitration_id:08X}"
    else:
        can_id = f"{msg.arbitration_id:03X}"
    data = "R" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return f"({stamp:.6f}) {channel} {can_id}#{data}"


def parse_line(line: str) -> LoggedFrame:
    match = _LINE.match(line.strip())
    if match is None:
        raise LogError(f"not a candump log line: {line.strip()[:80]!r}")
    stamp, channel, can_id, data = match.groups()
    value = int(can_id, 16)
    extended = len(can_id) == 8
    error = extended and bool(value & CAN_ERR_FLAG)
    if error:
        value &= ~CAN_ERR_FLAG
    elif value > (0x1FFFFFFF if extended else 0x7FF):
        raise LogError(f"CAN id {can_id} out of range: {line.strip()[:80]!r}")
    remote = data == "R"
    msg = can.Message(timestamp=float(stamp), arbitration_id=value, is_extended_id=extended,
                      is_error_frame=error, is_remote_frame=remote, channel=channel,
                      data=None if remote else bytes.fromhex(data))
    return LoggedFrame(float(stamp), channel, msg)


class CandumpWriter(can.Listener):
    """Writes frames to a text stream; a python-can Listener for a Notifier, and the sink of
    ``LoggedBus``. Thread-safe: the buses of one robot share one log."""

    def __init__(self, stream: IO[str], channel: str | None = None) -> None:
        self._stream = stream
        self._channel = channel
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        self.write(msg, self._channel or str(msg.channel or "can0"))

    def write(self, msg: can.Message, channel: str) -> None:
        # Frames built for sending carry no timestamp; the log needs the time they went out.
        stamp = msg.timestamp or time.time()
        line = format_line(msg, channel, stamp)
        with self._lock:
            self._stream.write(line + "\n")

    def stop(self) -> None:
        with self._lock:
            self._stream.flush()


class LoggedBus(can.BusABC):
    """A bus that logs every frame it sends and receives under ``channel``."""

    def __init__(self, bus: can.BusABC, writer: CandumpWriter, channel: str) -> None:
        self._inner = bus
        self._writer = writer
        self._log_channel = channel
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        self._writer.write(msg, self._log_channel)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if msg is not None:
            self._writer.write(msg, self._log_channel)
        return msg, False

    @property
    def state(self) -> can.BusState:
        return self._inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._inner.state = new_state

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


# Decoding -----------------------------------------------------------------------------


@dataclass(frozen=True)
class MotorBusMap:
    """What the decoder knows about one channel of motors."""

    models: Mapping[int, MotorModel]  # by motor id
    master_id: int = 0


class Decoder:
    """Turns log frames into dicts of physical units: ``kind`` is special, command, reply,
    base (the Ranger's frames on the base channel), error (an error frame) or remote."""

    def __init__(self, channels: Mapping[str, MotorBusMap], default: MotorBusMap | None = None,
                 base_channel: str | None = None) -> None:
        self._channels = dict(channels)
        self._default = default
        self._base_channel = base_channel

    @classmethod
    def for_config(cls, config: RobotConfig) -> Decoder:
        return cls({b.channel: MotorBusMap({m.id: m.model for m in b.motors}, b.master_id)
                    for b in config.buses},
                   base_channel=config.base.channel if config.base else None)

    @classmethod
    def for_model(cls, model: str | MotorModel, master_id: int = 0) -> Decoder:
        """Every non-master id on every channel is a motor of this model."""
        m = model_named(model) if isinstance(model, str) else model
        return cls({}, default=MotorBusMap(_AnyId(m), master_id))

    def decode(self, frame: LoggedFrame) -> dict[str, Any]:
        msg = frame.message
        out: dict[str, Any] = {"time": frame.timestamp, "channel": frame.channel,
                               "id": msg.arbitration_id}
        if msg.is_error_frame:
            return {**out, "kind": "error", "class": msg.arbitration_id}
        if msg.is_remote_frame:
            return {**out, "kind": "remote"}
        data = bytes(msg.data)
        if frame.channel == self._base_channel:
            return {**out, **_decode_base(msg.arbitration_id, data)}
        bus = self._channels.get(frame.channel, self._default)
        if bus is None:
            raise LogError(f"channel {frame.channel} is not a bus of the configuration")
        kind = special_kind(data)
        if kind is not None:
            return {**out, "kind": "special", "motor": msg.arbitration_id,
                    "special": kind.name.lower()}
        try:
            if msg.arbitration_id == bus.master_id:
                r = unpack_reply(data, bus.models)
                return {**out, "kind": "reply", "motor": r.motor_id, "position": r.position,
                        "velocity": r.velocity, "torque": r.torque, "extra": r.extra,
                        "error": r.error.name.lower()}
            model = bus.models.get(msg.arbitration_id)
            if model is None:
                raise LogError(f"command to motor id {msg.arbitration_id}, which is not on "
                               f"{frame.channel}")
            c = unpack_command(data, model)
        except MitError as e:
            raise LogError(f"{frame.channel} {msg.arbitration_id:03X}: {e}") from None
        return {**out, "kind": "command", "motor": msg.arbitration_id, "position": c.position,
                "velocity": c.velocity, "kp": c.kp, "kd": c.kd, "torque": c.torque}


class _AnyId(Mapping[int, MotorModel]):
    """Every id maps to one model (``--model``: the log's motors are not otherwise known)."""

    def __init__(self, model: MotorModel) -> None:
        self._model = model

    def __getitem__(self, key: int) -> MotorModel:
        return self._model

    def __iter__(self) -> Iterator[int]:
        return iter(range(0x800))

    def __len__(self) -> int:
        return 0x800


def _decode_base(arbitration_id: int, data: bytes) -> dict[str, Any]:
    if len(data) < 8 and arbitration_id != ranger.ENABLE_ID:
        raise LogError(f"base frame {arbitration_id:03X} has {len(data)} bytes, expected 8")
    if arbitration_id == ranger.ENABLE_ID:
        return {"kind": "base", "frame": "enable", "can_mode": bool(data and data[0] == 1)}
    if arbitration_id in (ranger.MOTION_ID, ranger.MOTION_STATE_ID):
        m = ranger.unpack_motion(data)
        frame = "motion_command" if arbitration_id == ranger.MOTION_ID else "motion_state"
        return {"kind": "base", "frame": frame, "linear": m.linear, "angular": m.angular,
                "lateral": m.lateral, "steering": m.steering}
    if arbitration_id in (ranger.MODE_ID, ranger.MODE_STATE_ID):
        if data[0] not in ranger.MotionMode._value2member_map_:
            raise LogError(f"base frame {arbitration_id:03X}: unknown motion mode {data[0]}")
        frame = "mode_command" if arbitration_id == ranger.MODE_ID else "mode_state"
        return {"kind": "base", "frame": frame, "mode": ranger.MotionMode(data[0]).name.lower()}
    if arbitration_id == ranger.STATE_ID:
        s = ranger.unpack_status(data)
        return {"kind": "base", "frame": "state", "vehicle_state": s.vehicle_state,
                "control_mode": s.control_mode, "battery_voltage": s.battery_voltage,
                "error_code": s.error_code}
    if arbitration_id == ranger.ODOMETRY_ID:
        left, right = ranger.unpack_odometry(data)
        return {"kind": "base", "frame": "odometry", "left_mm": left, "right_mm": right}
    raise LogError(f"base frame id {arbitration_id:03X} is not one the Ranger uses")


def format_decoded(d: Mapping[str, Any]) -> str:
    """One human-readable line per decoded frame."""
    head = f"({d['time']:.6f}) {d['channel']} {d['id']:03X} {d['kind']:<8}"
    kind = d["kind"]
    if kind == "special":
        return f"{head} motor {d['motor']} {d['special']}"
    if kind == "command":
        return (f"{head} motor {d['motor']} p {d['position']:+.4f} rad  v {d['velocity']:+.3f}"
                f" rad/s  kp {d['kp']:.2f}  kd {d['kd']:.3f}  t {d['torque']:+.3f} N·m")
    if kind == "reply":
        extra = "" if d["extra"] is None else f"  b6 {d['extra']}"
        return (f"{head} motor {d['motor']} p {d['position']:+.4f} rad  v {d['velocity']:+.3f}"
                f" rad/s  t {d['torque']:+.3f} N·m{extra}  error {d['error']}")
    if kind == "base":
        fields = "  ".join(f"{k} {v}" for k, v in d.items()
                           if k not in ("time", "channel", "id", "kind", "frame"))
        return f"{head} {d['frame']}  {fields}"
    if kind == "error":
        return f"{head} class 0x{d['class']:X}"
    return head
