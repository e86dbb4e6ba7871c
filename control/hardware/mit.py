"""MIT mini-cheetah CAN protocol (DESIGN §6): a pure codec, no I/O.

Frames are plain ``bytes``; the bus module wraps them in python-can messages. Every
scaling goes through a ``MotorModel`` because the firmware scales by ranges compiled into
it and never reports them: a host using the wrong range mis-scales silently.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike


class MitError(ValueError):
    """A frame that cannot be a valid MIT frame for the configured motors."""


class Special(IntEnum):
    """Last byte of the special frames; the first seven bytes are all 0xFF."""

    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    SET_ZERO = 0xFE


class MotorError(IntEnum):
    """Byte 7 of an 8-byte reply on firmwares that report faults (CubeMars AK)."""

    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER = 5
    PHASE_IMBALANCE = 6


_SPECIAL_CODES = frozenset(int(k) for k in Special)
_ERRORS_BY_CODE = {int(e): e for e in MotorError}


def special_frame(kind: Special) -> bytes:
    return b"\xff" * 7 + bytes([kind])


def special_kind(data: bytes) -> Special | None:
    """Which special frame ``data`` is, or None for a command frame."""
    if len(data) == 8 and data[:7] == b"\xff" * 7 and data[7] in _SPECIAL_CODES:
        return Special(data[7])
    return None


@dataclass(frozen=True)
class Span:
    """One quantity's [low, high] range as compiled into the firmware."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise MitError(f"invalid range [{self.low}, {self.high}]")

    def clamp(self, x: float) -> float:
        if not math.isfinite(x):
            # NaN would encode as an arbitrary raw value; refuse rather than send it.
            raise MitError(f"cannot encode non-finite value {x}")
        return min(max(x, self.low), self.high)

    def lsb(self, bits: int) -> float:
        return (self.high - self.low) / ((1 << bits) - 1)


def float_to_uint(x: float, span: Span, bits: int) -> int:
    """The firmware's float_to_uint (truncating), after host-side clamping: the firmware
    itself never clamps, so an out-of-range value would wrap into the bit field."""
    x = span.clamp(x)
    return int((x - span.low) * ((1 << bits) - 1) / (span.high - span.low))


def uint_to_float(u: int, span: Span, bits: int) -> float:
    return u * (span.high - span.low) / ((1 << bits) - 1) + span.low


@dataclass(frozen=True)
class MotorModel:
    """A motor model and firmware variant: the ranges both ends must agree on."""

    name: str
    position: Span  # rad
    velocity: Span  # rad/s
    torque: Span  # N·m; replies reuse it for the torque (or current) estimate
    kp: Span = Span(0.0, 500.0)  # N·m/rad
    kd: Span = Span(0.0, 5.0)  # N·m·s/rad


def _symmetric(name: str, p: float, v: float, t: float) -> MotorModel:
    return MotorModel(name, Span(-p, p), Span(-v, v), Span(-t, t))


# The paper's actuators: P ±12.5 rad as on the mini-cheetah firmware; V about twice the
# rated joint speed (control/robot/description.py) so that the safety check's 1.5× velocity
# fault stays representable; T 1.25× the peak torque so that readings above the rating
# (safety faults at 1.05×) do not saturate into looking nominal.
# CubeMars AK ranges are those of the AK-series driver manual (MIT mode) as recalled, not
# checked against a datasheet here; V and T differ between firmware releases, so name the
# variant the motor runs. A variant is MODEL@FIRMWARE: the AK80-9's velocity range is
# ±50 rad/s on current firmware, ±22.5 on V1.1 and ±25.64 on V2 (what other tools that
# speak MIT to AK80-9s assume).
MODELS: Mapping[str, MotorModel] = {m.name: m for m in (
    _symmetric("qdd_20nm_9to1", 12.5, 25.0, 25.0),
    _symmetric("qdd_12nm_40to1", 12.5, 12.0, 15.0),
    _symmetric("qdd_3nm_10to1", 12.5, 40.0, 3.75),
    _symmetric("ak10-9", 12.5, 50.0, 65.0),
    _symmetric("ak80-9", 12.5, 50.0, 18.0),
    _symmetric("ak80-9@v1.1", 12.5, 22.5, 18.0),
    _symmetric("ak80-9@v2", 12.5, 25.64, 18.0),
    _symmetric("ak70-10", 12.5, 50.0, 25.0),
    _symmetric("ak60-6", 12.5, 45.0, 15.0),
)}

_SPAN_KEYS = ("position", "velocity", "torque", "kp", "kd")


def model_named(name: str) -> MotorModel:
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise MitError(f"unknown motor model {name!r}; known: {', '.join(MODELS)}") from None


def model_from_spec(spec: str) -> MotorModel:
    """A model named on a command line: a known name (``ak80-9@v2``), or inline ranges
    over a known base or none, ``ak80-9,velocity=-25.64:25.64`` or
    ``position=-12.5:12.5,velocity=-50:50,torque=-18:18`` (kp and kd default to the
    protocol's usual 0..500 and 0..5)."""
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    if not parts:
        raise MitError("an empty motor model")
    if len(parts) == 1 and "=" not in parts[0]:
        return model_named(parts[0])
    values: dict[str, Any] = {"name": spec}
    if "=" not in parts[0]:
        values["base"] = parts.pop(0)
    for part in parts:
        key, _, span = part.partition("=")
        low, sep, high = span.partition(":")
        if not sep:
            raise MitError(f"{part!r}: a range is KEY=LOW:HIGH, e.g. velocity=-50:50")
        try:
            values[key.strip()] = (float(low), float(high))
        except ValueError:
            raise MitError(f"{part!r}: LOW and HIGH must be numbers") from None
    return model_from_config(values)


def describe(model: MotorModel) -> str:
    """The ranges a model scales by, in the units of each."""
    return (f"{model.name}: position {model.position.low:g}..{model.position.high:g} rad, "
            f"velocity {model.velocity.low:g}..{model.velocity.high:g} rad/s, torque "
            f"{model.torque.low:g}..{model.torque.high:g} N·m, kp {model.kp.low:g}.."
            f"{model.kp.high:g}, kd {model.kd.low:g}..{model.kd.high:g}")


def model_from_config(values: Mapping[str, Any]) -> MotorModel:
    """A model from configuration: ``{"name": ..., "base": "ak80-9", "velocity": [-65, 65]}``.

    Ranges not given come from ``base`` (or the protocol's usual kp/kd when there is no
    base); position, velocity and torque are required without a base.
    """
    unknown = set(values) - {"name", "base", *_SPAN_KEYS}
    if unknown:
        raise MitError(f"unknown motor model keys: {', '.join(sorted(unknown))}")
    if "name" not in values:
        raise MitError("a custom motor model needs a name")
    spans: dict[str, Span] = {}
    if "base" in values:
        base = model_named(str(values["base"]))
        spans = {k: getattr(base, k) for k in _SPAN_KEYS}
    for key in _SPAN_KEYS:
        if key in values:
            low, high = values[key]
            spans[key] = Span(float(low), float(high))
    missing = [k for k in ("position", "velocity", "torque") if k not in spans]
    if missing:
        raise MitError(f"motor model {values['name']!r} lacks {', '.join(missing)}")
    return MotorModel(str(values["name"]), **spans)


@dataclass(frozen=True)
class MitCommand:
    """One motor's command, in the motor's own frame and units."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


_COMMAND_FIELDS = ("position", "velocity", "kp", "kd", "torque")
_COMMAND_BITS = (16, 12, 12, 12, 12)
_SPECIAL_WORD_HIGH = (1 << 56) - 1  # the seven 0xFF bytes of a special frame


class CommandPacker:
    """Packs the commands of a bus's motors, each with its own model, in one vectorized
    pass: the control cycle packs a bus's eight commands at once (DESIGN §10: host compute
    well under the period). ``pack_command`` packs one through it, so the golden frames and
    the round-trip properties test this code.

    A frame is the 64-bit word p16 | v12 | kp12 | kd12 | t12, MSB first; each field is the
    firmware's float_to_uint (truncating) after host-side clamping, computed with the same
    floating-point operations in the same order as ``float_to_uint``.
    """

    def __init__(self, models: Sequence[MotorModel]) -> None:
        spans = [[getattr(m, f) for m in models] for f in _COMMAND_FIELDS]
        self._low = np.array([[s.low for s in row] for row in spans])
        self._high = np.array([[s.high for s in row] for row in spans])
        self._width = self._high - self._low
        self._top = np.array([[(1 << bits) - 1] for bits in _COMMAND_BITS], float)
        self.motors = len(models)

    def pack(self, position: ArrayLike, velocity: ArrayLike, kp: ArrayLike, kd: ArrayLike,
             torque: ArrayLike) -> list[bytes]:
        x = np.array([position, velocity, kp, kd, torque], float).reshape(5, self.motors)
        if not np.isfinite(x).all():
            # NaN would encode as an arbitrary raw value; refuse rather than send it.
            raise MitError(f"cannot encode non-finite value {x[~np.isfinite(x)][0]}")
        x = np.minimum(np.maximum(x, self._low), self._high)
        fields = ((x - self._low) * self._top / self._width).astype(np.int64).tolist()
        frames = []
        for p, v, kp_, kd_, t in zip(*fields, strict=True):
            word = (p << 48) | (v << 36) | (kp_ << 24) | (kd_ << 12) | t
            if word >> 8 == _SPECIAL_WORD_HIGH and word & 0xFF in _SPECIAL_CODES:
                # Every field at its maximum would read as enter/exit/zero to the firmware,
                # which tests for special frames first; a few torque LSBs less is harmless.
                word = (word & ~0xFF) | 0xFB
            frames.append(word.to_bytes(8, "big"))
        return frames


def pack_command(command: MitCommand, model: MotorModel) -> bytes:
    """p16 | v12 | kp12 | kd12 | t12, MSB first."""
    return CommandPacker([model]).pack(command.position, command.velocity, command.kp,
                                       command.kd, command.torque)[0]


def unpack_command(data: bytes, model: MotorModel) -> MitCommand:
    if len(data) != 8:
        raise MitError(f"command frame has {len(data)} bytes, expected 8")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(uint_to_float(p, model.position, 16), uint_to_float(v, model.velocity, 12),
                      uint_to_float(kp, model.kp, 12), uint_to_float(kd, model.kd, 12),
                      uint_to_float(t, model.torque, 12))


class MotorReply(NamedTuple):
    # A NamedTuple rather than a frozen dataclass: the bus decodes one per motor per
    # cycle, and this is four times cheaper to make.
    motor_id: int
    position: float
    velocity: float
    torque: float
    extra: int | None = None  # byte 6: temperature or bus voltage, firmware-dependent
    error: MotorError = MotorError.NONE  # byte 7; NONE on 6- and 7-byte firmwares


REPLY_LENGTHS = (6, 7, 8)


def pack_reply(reply: MotorReply, model: MotorModel, length: int = 8) -> bytes:
    if length not in REPLY_LENGTHS:
        raise MitError(f"reply length {length} not one of {REPLY_LENGTHS}")
    p = float_to_uint(reply.position, model.position, 16)
    v = float_to_uint(reply.velocity, model.velocity, 12)
    t = float_to_uint(reply.torque, model.torque, 12)
    data = bytes([reply.motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8),
                  t & 0xFF, reply.extra or 0, reply.error])
    return data[:length]


def unpack_reply(data: bytes, models: Mapping[int, MotorModel]) -> MotorReply:
    """Decode a reply; ``models`` maps the ids expected on this bus to their models."""
    if len(data) not in REPLY_LENGTHS:
        raise MitError(f"reply has {len(data)} bytes, expected one of {REPLY_LENGTHS}")
    model = models.get(data[0])
    if model is None:
        raise MitError(f"reply from unknown motor id {data[0]}")
    error = MotorError.NONE
    if len(data) == 8:
        code = _ERRORS_BY_CODE.get(data[7])
        if code is None:
            raise MitError(f"motor {data[0]} reports unknown error code {data[7]}")
        error = code
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    return MotorReply(data[0], uint_to_float(p, model.position, 16),
                      uint_to_float(v, model.velocity, 12), uint_to_float(t, model.torque, 12),
                      data[6] if len(data) >= 7 else None, error)


def frame_bits(dlc: int, worst_case_stuffing: bool = False) -> int:
    """Bit times of a classic CAN 2.0A data frame including the 3-bit interframe space.

    47 fixed bits + 8 per data byte; stuffing adds at most one bit per four of the 34 + 8·dlc
    bits it applies to. 8 bytes: 111–135, 6 bytes: 95–115 (DESIGN §6).
    """
    bits = 47 + 8 * dlc
    if worst_case_stuffing:
        bits += (34 + 8 * dlc - 1) // 4
    return bits
