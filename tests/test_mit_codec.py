"""MIT protocol codec: round trips, hand-computed golden frames, clamping, malformed input."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.hardware.mit import (
    MODELS,
    CommandPacker,
    MitCommand,
    MitError,
    MotorError,
    MotorModel,
    MotorReply,
    Span,
    Special,
    float_to_uint,
    frame_bits,
    model_from_config,
    model_named,
    pack_command,
    pack_reply,
    special_frame,
    special_kind,
    unpack_command,
    unpack_reply,
)

QDD20 = model_named("qdd_20nm_9to1")  # P ±12.5, V ±25, T ±25, KP 0–500, KD 0–5
AK80 = model_named("ak80-9")  # P ±12.5, V ±50, T ±18
EPS = 1e-9


def _in(span: Span) -> st.SearchStrategy[float]:
    return st.floats(span.low, span.high, allow_nan=False)


@st.composite
def model_and_command(draw: st.DrawFn):
    model = MODELS[draw(st.sampled_from(sorted(MODELS)))]
    return model, MitCommand(draw(_in(model.position)), draw(_in(model.velocity)),
                             draw(_in(model.kp)), draw(_in(model.kd)), draw(_in(model.torque)))


@settings(max_examples=400, deadline=None)
@given(model_and_command())
def test_command_round_trip_within_one_lsb(case):
    model, cmd = case
    data = pack_command(cmd, model)
    back = unpack_command(data, model)
    # The one exception: a frame that would read as a special frame loses up to 4 LSB of
    # torque (test_all_max_command_never_reads_as_special_frame).
    t_tolerance = 4 if data[:7] == b"\xff" * 7 else 1
    assert abs(back.position - cmd.position) <= model.position.lsb(16) + EPS
    assert abs(back.velocity - cmd.velocity) <= model.velocity.lsb(12) + EPS
    assert abs(back.kp - cmd.kp) <= model.kp.lsb(12) + EPS
    assert abs(back.kd - cmd.kd) <= model.kd.lsb(12) + EPS
    assert abs(back.torque - cmd.torque) <= t_tolerance * model.torque.lsb(12) + EPS


@st.composite
def model_and_reply(draw: st.DrawFn):
    model = MODELS[draw(st.sampled_from(sorted(MODELS)))]
    length = draw(st.sampled_from((6, 7, 8)))
    reply = MotorReply(draw(st.integers(1, 127)), draw(_in(model.position)),
                       draw(_in(model.velocity)), draw(_in(model.torque)),
                       draw(st.integers(0, 255)) if length >= 7 else None,
                       draw(st.sampled_from(list(MotorError))) if length == 8 else MotorError.NONE)
    return model, reply, length


@settings(max_examples=400, deadline=None)
@given(model_and_reply())
def test_reply_round_trip_within_one_lsb(case):
    model, reply, length = case
    data = pack_reply(reply, model, length)
    assert len(data) == length
    back = unpack_reply(data, {reply.motor_id: model})
    assert back.motor_id == reply.motor_id
    assert abs(back.position - reply.position) <= model.position.lsb(16) + EPS
    assert abs(back.velocity - reply.velocity) <= model.velocity.lsb(12) + EPS
    assert abs(back.torque - reply.torque) <= model.torque.lsb(12) + EPS
    assert back.extra == reply.extra
    assert back.error == reply.error


def test_special_frames():
    assert special_frame(Special.ENTER_MOTOR_MODE) == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert special_frame(Special.EXIT_MOTOR_MODE) == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert special_frame(Special.SET_ZERO) == bytes.fromhex("FFFFFFFFFFFFFFFE")
    for kind in Special:
        assert special_kind(special_frame(kind)) is kind
    assert special_kind(bytes.fromhex("FFFFFFFFFFFFFFFB")) is None
    assert special_kind(bytes.fromhex("FFFFFFFFFFFFFC")) is None  # 7 bytes


def test_golden_command_zero():
    # p: (0+12.5)·65535/25 = 32767.5 → 32767 = 0x7FFF
    # v: (0+25)·4095/50 = 2047.5 → 2047 = 0x7FF;  kp = kd = 0;  t: as v → 0x7FF
    # b0 7F b1 FF | b2 v>>4 = 7F | b3 (v&F)<<4 | kp>>8 = F0 | b4 00 | b5 kd>>4 = 00
    # b6 (kd&F)<<4 | t>>8 = 07 | b7 t&FF = FF
    assert pack_command(MitCommand(0, 0, 0, 0, 0), QDD20) == bytes.fromhex("7FFF7FF0000007FF")


def test_golden_command_extremes():
    # p 12.5 → 65535 = FFFF; v −25 → 0; kp 500 → 4095 = FFF;
    # kd 2.5: 2.5·4095/5 = 2047.5 → 2047 = 7FF; t −25 → 0
    # b2 00 | b3 0<<4 | F = 0F | b4 FF | b5 7F | b6 F<<4 | 0 = F0 | b7 00
    cmd = MitCommand(12.5, -25, 500, 2.5, -25)
    assert pack_command(cmd, QDD20) == bytes.fromhex("FFFF000FFF7FF000")


def test_golden_command_typical():
    # p 1.0: 13.5·65535/25 = 35388.9 → 35388 = 0x8A3C
    # v 5: 30·4095/50 = 2457 = 0x999;  kp 50: 50·4095/500 = 409.5 → 409 = 0x199
    # kd 1: 4095/5 = 819 = 0x333;  t 2: 27·4095/50 = 2211.3 → 2211 = 0x8A3
    # b0 8A b1 3C | b2 99 | b3 9<<4 | 1 = 91 | b4 99 | b5 33 | b6 3<<4 | 8 = 38 | b7 A3
    cmd = MitCommand(1.0, 5.0, 50.0, 1.0, 2.0)
    assert pack_command(cmd, QDD20) == bytes.fromhex("8A3C9991993338A3")


def test_golden_replies():
    # AK80-9: p raw 0x8000 = 32768 → 32768·25/65535 − 12.5 = 12.5/65535
    # v raw b3<<4 | b4>>4 = 0x800 = 2048 → 2048·100/4095 − 50 = 50/4095
    # t raw (b4&F)<<8 | b5 = 0x800 → 2048·36/4095 − 18 = 18/4095
    r = unpack_reply(bytes.fromhex("0180008008002800"), {1: AK80})
    assert r.motor_id == 1
    assert r.position == pytest.approx(12.5 / 65535)
    assert r.velocity == pytest.approx(50 / 4095)
    assert r.torque == pytest.approx(18 / 4095)
    assert (r.extra, r.error) == (0x28, MotorError.NONE)
    # 6 bytes, all ones: every field at its maximum, no extra byte, no error byte.
    r6 = unpack_reply(bytes.fromhex("02FFFFFFFFFF"), {2: AK80})
    assert (r6.position, r6.velocity, r6.torque, r6.extra) == (12.5, 50.0, 18.0, None)
    # 7 bytes, all zeros: every field at its minimum, byte 6 = 0x1E.
    r7 = unpack_reply(bytes.fromhex("0300000000001E"), {3: AK80})
    assert (r7.position, r7.velocity, r7.torque, r7.extra) == (-12.5, -50.0, -18.0, 0x1E)
    assert r7.error is MotorError.NONE


@pytest.mark.parametrize("code,error", [(1, MotorError.OVER_TEMPERATURE),
                                        (2, MotorError.OVER_CURRENT),
                                        (3, MotorError.OVER_VOLTAGE),
                                        (4, MotorError.UNDER_VOLTAGE),
                                        (5, MotorError.ENCODER),
                                        (6, MotorError.PHASE_IMBALANCE)])
def test_error_codes(code, error):
    assert unpack_reply(bytes.fromhex("0180008008002800")[:7] + bytes([code]),
                        {1: AK80}).error is error


def test_out_of_range_inputs_are_clamped():
    top = pack_command(MitCommand(12.5, 25, 500, 5, 24.0), QDD20)
    assert pack_command(MitCommand(1e3, 1e3, 1e4, 100, 24.0), QDD20) == top
    bottom = pack_command(MitCommand(-12.5, -25, 0, 0, -25), QDD20)
    assert pack_command(MitCommand(-1e3, -1e3, -5, -1, -1e3), QDD20) == bottom
    back = unpack_command(pack_command(MitCommand(0, 0, 0, 0, 99.0), QDD20), QDD20)
    assert back.torque == 25.0


def _reference_frame(cmd: MitCommand, model: MotorModel) -> bytes:
    """The bit layout of DESIGN §6 field by field, with the scalar float_to_uint."""
    p = float_to_uint(cmd.position, model.position, 16)
    v = float_to_uint(cmd.velocity, model.velocity, 12)
    kp = float_to_uint(cmd.kp, model.kp, 12)
    kd = float_to_uint(cmd.kd, model.kd, 12)
    t = float_to_uint(cmd.torque, model.torque, 12)
    data = bytearray([p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF,
                      kd >> 4, ((kd & 0xF) << 4) | (t >> 8), t & 0xFF])
    if special_kind(bytes(data)) is not None:
        data[7] = 0xFB
    return bytes(data)


_wide = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(MODELS)), _wide, _wide, _wide, _wide, _wide),
                min_size=1, max_size=8))
def test_a_bus_packed_at_once_equals_each_motor_packed_by_the_bit_layout(motors):
    """The control cycle packs a bus's motors in one vectorized pass, each with its own
    model: every frame must be bit for bit the one the scalar layout gives, in or out of
    range."""
    models = [MODELS[m[0]] for m in motors]
    commands = [MitCommand(*m[1:]) for m in motors]
    columns = list(zip(*(m[1:] for m in motors), strict=True))
    frames = CommandPacker(models).pack(*columns)
    assert frames == [_reference_frame(c, m) for c, m in zip(commands, models, strict=True)]


def test_a_bus_packed_at_once_refuses_one_non_finite_value_and_clamps_the_largest():
    packer = CommandPacker([QDD20] * 8)
    zeros = [0.0] * 8
    with pytest.raises(MitError, match="non-finite"):
        packer.pack(zeros, zeros, zeros, [0.0] * 7 + [math.nan], zeros)
    huge = [1.7e308] * 8
    assert packer.pack(huge, huge, huge, huge, [-1.7e308] * 8) == [
        pack_command(MitCommand(12.5, 25, 500, 5, -25), QDD20)] * 8


def test_non_finite_input_refused():
    for bad in (math.nan, math.inf):
        with pytest.raises(MitError, match="non-finite"):
            pack_command(MitCommand(bad, 0, 0, 0, 0), QDD20)


def test_all_max_command_never_reads_as_special_frame():
    # Every other field at its maximum and t raw 25 − 1.5 LSB → 4093 = 0xFFD: the bytes
    # would be FF…FD, "exit motor mode"; the codec sends t raw 0xFFB instead.
    t = 25 - 1.5 * QDD20.torque.lsb(12)
    data = pack_command(MitCommand(12.5, 25, 500, 5, t), QDD20)
    assert special_kind(data) is None
    assert data == bytes.fromhex("FFFFFFFFFFFFFFFB")


@pytest.mark.parametrize("data,message", [
    (bytes.fromhex("0180008008"), "5 bytes"),
    (bytes.fromhex("018000800800280000"), "9 bytes"),
    (bytes.fromhex("0980008008002800"), "unknown motor id 9"),
    (bytes.fromhex("0180008008002807"), "unknown error code 7"),
])
def test_malformed_replies_raise(data, message):
    with pytest.raises(MitError, match=message):
        unpack_reply(data, {1: AK80})


def test_command_frame_length_checked():
    with pytest.raises(MitError, match="7 bytes"):
        unpack_command(bytes(7), QDD20)


def test_paper_models_cover_their_ratings():
    for name, peak in (("qdd_20nm_9to1", 20.0), ("qdd_12nm_40to1", 12.0),
                       ("qdd_3nm_10to1", 3.0)):
        m = model_named(name)
        assert m.position == Span(-12.5, 12.5)
        assert m.torque.high > peak and m.torque.low < -peak
        assert (m.kp, m.kd) == (Span(0, 500), Span(0, 5))


def test_custom_model_from_config():
    m = model_from_config({"name": "ak80-9-v3", "base": "AK80-9", "velocity": [-65, 65]})
    assert m.velocity == Span(-65, 65)
    assert (m.position, m.torque) == (AK80.position, AK80.torque)
    full = model_from_config({"name": "bench", "position": [-4, 4], "velocity": [-10, 10],
                              "torque": [-2, 2]})
    assert full.kp == Span(0, 500)
    with pytest.raises(MitError, match="lacks torque"):
        model_from_config({"name": "x", "position": [-4, 4], "velocity": [-1, 1]})
    with pytest.raises(MitError, match="unknown motor model keys: vel"):
        model_from_config({"name": "x", "base": "ak80-9", "vel": [-1, 1]})
    with pytest.raises(MitError, match="unknown motor model 'ak99'"):
        model_from_config({"name": "x", "base": "ak99"})
    with pytest.raises(MitError, match="invalid range"):
        model_from_config({"name": "x", "base": "ak80-9", "torque": [5, -5]})


def test_frame_bits_match_design_budget():
    assert (frame_bits(8), frame_bits(8, True)) == (111, 135)
    assert (frame_bits(6), frame_bits(6, True)) == (95, 115)
