"""candump lines: round trip, golden decodes, and the `robocopilot can decode` command."""

from __future__ import annotations

import io
import json
import uuid
from pathlib import Path

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from control.hardware.canlog import (
    CandumpWriter,
    Decoder,
    LogError,
    LoggedBus,
    format_line,
    parse_line,
)
from control.hardware.config import load_config
from robocopilot.cli import build_parser
from robocopilot.hardware_commands import add_commands

EXAMPLE = Path(__file__).parent.parent / "config" / "robocopilot.example.toml"

frames = st.one_of(
    st.builds(lambda i, d: can.Message(arbitration_id=i, data=d, is_extended_id=False),
              st.integers(0, 0x7FF), st.binary(max_size=8)),
    st.builds(lambda i, d: can.Message(arbitration_id=i, data=d, is_extended_id=True),
              st.integers(0, 0x1FFFFFFF), st.binary(max_size=8)),
    st.builds(lambda i: can.Message(arbitration_id=i, is_remote_frame=True,
                                    is_extended_id=False), st.integers(0, 0x7FF)),
    st.builds(lambda c: can.Message(arbitration_id=c, is_error_frame=True, data=bytes(8),
                                    is_extended_id=True), st.integers(1, 0x1FF)),
)


@given(frames, st.floats(0, 4e9, allow_nan=False), st.sampled_from(["can0", "vcan1", "x-y"]))
def test_line_round_trip(msg, stamp, channel):
    line = format_line(msg, channel, stamp)
    back = parse_line(line)
    assert back.channel == channel
    assert back.timestamp == pytest.approx(stamp, abs=1e-6)
    m = back.message
    assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame) == \
        (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)
    if not msg.is_remote_frame:
        assert bytes(m.data) == bytes(msg.data)
    assert format_line(m, channel, back.timestamp) == line


def test_golden_lines_decode():
    decoder = Decoder.for_model("qdd_20nm_9to1")
    enter = decoder.decode(parse_line("(1699999999.123456) can0 001#FFFFFFFFFFFFFFFC"))
    assert enter["kind"] == "special" and enter["special"] == "enter_motor_mode"
    assert enter["time"] == 1699999999.123456 and enter["motor"] == 1
    # p = 0x8000 -> +0.0002 rad (one LSB above the middle); v = 0x7FF -> middle; kp = 0x19A
    # of 0..500 -> 50.06; kd = 0x333 -> 1.0; t = 0x800 -> +0.006 N·m.
    c = decoder.decode(parse_line("(1.000000) can0 002#80007FF19A333800"))
    assert c["kind"] == "command" and c["motor"] == 2
    assert c["position"] == pytest.approx(0.0, abs=4e-4)
    assert c["kp"] == pytest.approx(50.06, abs=0.01)
    assert c["kd"] == pytest.approx(1.0, abs=2e-3)
    assert c["torque"] == pytest.approx(0.0, abs=0.02)
    # Reply from motor 3: p = 0xFFFF -> +12.5 rad, v = 0x000 -> -25 rad/s, i = 0xFFF ->
    # +25 N·m, temperature 40, error 1 (over-temperature).
    r = decoder.decode(parse_line("(2.5) can0 000#03FFFF000FFF2801"))
    assert r["kind"] == "reply" and r["motor"] == 3
    assert (r["position"], r["velocity"], r["torque"]) == pytest.approx((12.5, -25.0, 25.0))
    assert r["extra"] == 40 and r["error"] == "over_temperature"


def test_config_decoder_uses_each_channels_models_and_the_base():
    decoder = Decoder.for_config(load_config(EXAMPLE))
    # Motor 8 on can0 is the left gripper (qdd_3nm, T ±3.75): full-scale torque reads 3.75.
    r = decoder.decode(parse_line("(0.0) can0 000#0880007FFFFF"))
    assert r["torque"] == pytest.approx(3.75)
    base = decoder.decode(parse_line("(0.0) can5 111#03E800000000FE0C"))
    assert base == {"time": 0.0, "channel": "can5", "id": 0x111, "kind": "base",
                    "frame": "motion_command", "linear": 1.0, "angular": 0.0, "lateral": 0.0,
                    "steering": -0.5}
    with pytest.raises(LogError, match="not a bus"):
        decoder.decode(parse_line("(0.0) can9 001#00"))
    with pytest.raises(LogError, match="unknown motor id 9"):
        decoder.decode(parse_line("(0.0) can0 000#0980007FFFFF"))


@pytest.mark.parametrize("line", ["garbage", "(1.0) can0 001#F", "(1.0) can0 1#00",
                                  "(1.0) can0 001#" + "00" * 9, "(x) can0 001#00"])
def test_malformed_lines_are_log_errors(line):
    with pytest.raises(LogError):
        parse_line(line)


def test_writer_as_notifier_listener_and_bus_wrapper():
    channel = f"log-{uuid.uuid4().hex}"
    heard, sent = io.StringIO(), io.StringIO()
    with can.Bus(channel=channel, interface="virtual") as far, \
            can.Bus(channel=channel, interface="virtual") as near:
        notifier = can.Notifier(far, [CandumpWriter(heard, "can0")])
        logged = LoggedBus(near, CandumpWriter(sent), "can0")
        logged.send(can.Message(arbitration_id=1, data=bytes.fromhex("FFFFFFFFFFFFFFFC"),
                                is_extended_id=False))
        far.send(can.Message(arbitration_id=0, data=bytes(6), is_extended_id=False))
        assert logged.recv(timeout=1.0) is not None
        notifier.stop()
    assert heard.getvalue().split()[1:] == ["can0", "001#FFFFFFFFFFFFFFFC"]
    lines = sent.getvalue().splitlines()
    assert [line.split()[2] for line in lines] == ["001#FFFFFFFFFFFFFFFC", "000#000000000000"]


def run_cli(argv, monkeypatch, capsys, stdin: str = ""):
    import argparse
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if "can" not in sub.choices:  # until robocopilot/cli.py lists this module
        add_commands(sub)
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    args = parser.parse_args(argv)
    code = args.func(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_decode_command_json_and_bad_lines(tmp_path, monkeypatch, capsys):
    log = tmp_path / "run.log"
    log.write_text("(1.0) can0 001#FFFFFFFFFFFFFFFD\nnot a frame\n\n"
                   "(2.0) can0 000#0180007FF800\n")
    code, out, err = run_cli(["can", "decode", "--model", "ak80-9", "--json", str(log)],
                             monkeypatch, capsys)
    assert code == 1
    decoded = [json.loads(line) for line in out.splitlines()]
    assert [d["kind"] for d in decoded] == ["special", "reply"]
    assert f"{log}:2: not a candump log line" in err and "Traceback" not in err
    code, out, err = run_cli(["can", "decode", "--config", str(EXAMPLE)], monkeypatch, capsys,
                             stdin="(1.0) can0 001#FFFFFFFFFFFFFFFE\n")
    assert code == 0 and "set_zero" in out and err == ""


def test_decode_command_usage_errors(monkeypatch, capsys, tmp_path):
    from robocopilot.args import UsageError
    with pytest.raises(UsageError, match="unknown motor model"):
        run_cli(["can", "decode", "--model", "nope"], monkeypatch, capsys)
    with pytest.raises(UsageError, match="cannot read"):
        run_cli(["can", "decode", "--model", "ak80-9", str(tmp_path / "none.log")],
                monkeypatch, capsys)


AK80_9_VARIANTS = {"ak80-9@v1.1": 22.5, "ak80-9@v2": 25.64}


@given(st.sampled_from(sorted(AK80_9_VARIANTS)), st.booleans(),
       st.floats(-12.5, 12.5), st.floats(-1.0, 1.0), st.floats(-18.0, 18.0))
def test_an_older_ak80_9_decodes_within_one_step_by_its_variant(
        variant: str, inline: bool, position: float, share: float, torque: float) -> None:
    """Replies packed with an older AK80-9 firmware's velocity range, decoded as
    `can decode --model` does with that variant named or its ranges written inline, come
    back within one quantisation step of each field; read with the current firmware's
    ±50 rad/s they would be off by the ratio of the ranges."""
    from control.hardware.mit import MotorReply, model_from_spec, model_named, pack_reply

    limit = AK80_9_VARIANTS[variant]
    model = model_named(variant)
    assert (model.velocity.low, model.velocity.high) == (-limit, limit)
    spec = f"ak80-9,velocity=-{limit}:{limit}" if inline else variant
    decoder = Decoder.for_model(model_from_spec(spec))
    velocity = share * limit
    data = pack_reply(MotorReply(5, position, velocity, torque, extra=30), model)
    line = format_line(can.Message(arbitration_id=0, data=data, is_extended_id=False),
                       "can0", 1.0)
    r = decoder.decode(parse_line(line))
    assert r["kind"] == "reply" and r["motor"] == 5
    assert abs(r["position"] - position) <= model.position.lsb(16)
    assert abs(r["velocity"] - velocity) <= model.velocity.lsb(12)
    assert abs(r["torque"] - torque) <= model.torque.lsb(12)
    current = Decoder.for_model("ak80-9").decode(parse_line(line))
    assert current["velocity"] == pytest.approx(r["velocity"] * 50.0 / limit,
                                                abs=model_named("ak80-9").velocity.lsb(12))


def test_a_model_spec_names_a_variant_or_writes_its_ranges(monkeypatch, capsys):
    from control.hardware.mit import MitError, describe, model_from_spec

    assert model_from_spec("ak80-9@v2") == model_from_spec("ak80-9@V2")
    custom = model_from_spec("position=-12.5:12.5,velocity=-30:30,torque=-9:9")
    assert (custom.velocity.high, custom.kp.high, custom.kd.high) == (30.0, 500.0, 5.0)
    assert "velocity -30..30 rad/s" in describe(custom)
    for bad, why in (("ak80-9,velocity=-50", "KEY=LOW:HIGH"),
                     ("ak80-9,velocity=a:b", "must be numbers"),
                     ("ak80-9,speed=-1:1", "unknown motor model keys: speed"),
                     ("velocity=-1:1", "lacks position, torque"),
                     ("ak80-9,velocity=1:-1", "invalid range"), ("", "empty")):
        with pytest.raises(MitError, match=why):
            model_from_spec(bad)
    from robocopilot.args import UsageError
    with pytest.raises(UsageError, match="KEY=LOW:HIGH"):
        run_cli(["can", "decode", "--model", "ak80-9,velocity=-50"], monkeypatch, capsys)
    code, out, _ = run_cli(["can", "decode", "--model", "ak80-9@v1.1", "--json"], monkeypatch,
                           capsys, stdin="(2.0) can0 000#058000FFF800\n")
    assert code == 0 and json.loads(out)["velocity"] == pytest.approx(22.5)
