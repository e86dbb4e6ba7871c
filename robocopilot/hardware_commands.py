"""`robocopilot can decode` and `robocopilot calibrate`: the hardware backend's tools."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable
from typing import Any, TextIO

from robocopilot.args import UsageError


def add_commands(sub: Any) -> None:
    can_parser = sub.add_parser("can", help="CAN tools for the hardware backend")
    can_sub = can_parser.add_subparsers(dest="can_command", required=True)
    decode = can_sub.add_parser(
        "decode", help="decode a candump-format log into physical units",
        description="Each line `(ts) can0 001#FFFF...` becomes one decoded line: special "
                    "frames, commands (p, v, kp, kd, t) and replies (motor, p, v, torque, "
                    "error). Bad lines are reported on stderr and make the exit status 1.")
    source = decode.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="robot config (TOML): models per channel and motor id")
    source.add_argument("--model", help="one motor model for every motor in the log: a "
                                        "name or firmware variant (ak80-9, ak80-9@v2; "
                                        "control/hardware/mit.py MODELS), or inline ranges "
                                        "over one, ak80-9,velocity=-25.64:25.64")
    decode.add_argument("log", nargs="?", help="candump log file (default: stdin)")
    decode.add_argument("--json", action="store_true", help="one JSON object per line")
    decode.set_defaults(func=_cmd_can_decode)

    cal = sub.add_parser("calibrate", help="record zero offsets and directions joint by joint",
                         description="Puts the motors limp, asks you to hold each joint at "
                                     "its zero pose and then move it positive, and writes "
                                     "zero_offset and direction back into the config file "
                                     "(comments kept).")
    cal.add_argument("--config", required=True, help="robot config (TOML) to update")
    cal.add_argument("--bus", action="append", help="only this bus (repeatable)")
    cal.set_defaults(func=_cmd_calibrate)


def _cmd_can_decode(args: argparse.Namespace) -> int:
    from control.hardware.canlog import Decoder
    from control.hardware.config import ConfigError, load_config
    from control.hardware.mit import MitError, model_from_spec

    try:
        decoder = (Decoder.for_config(load_config(args.config)) if args.config
                   else Decoder.for_model(model_from_spec(args.model)))
    except (ConfigError, MitError) as e:
        raise UsageError(str(e)) from None
    if args.log is None:
        return decode_lines(sys.stdin, "<stdin>", decoder, args.json, sys.stdout, sys.stderr)
    try:
        with open(args.log, encoding="utf-8", errors="replace") as f:
            return decode_lines(f, args.log, decoder, args.json, sys.stdout, sys.stderr)
    except OSError as e:
        raise UsageError(f"cannot read {args.log}: {e.strerror}") from None


def decode_lines(lines: Iterable[str], source: str, decoder: Any, as_json: bool, out: TextIO,
                 err: TextIO) -> int:
    """Decode every line; a bad one is reported (file:line: why) and decoding goes on."""
    from control.hardware.canlog import LogError, format_decoded, parse_line

    bad = 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            decoded = decoder.decode(parse_line(line))
        except LogError as e:
            print(f"{source}:{number}: {e}", file=err)
            bad += 1
            continue
        out.write((json.dumps(decoded) if as_json else format_decoded(decoded)) + "\n")
    if bad:
        print(f"{source}: {bad} line(s) could not be decoded", file=err)
    return 1 if bad else 0


def _cmd_calibrate(args: argparse.Namespace, ask: Callable[[str], str] = input) -> int:
    from control.hardware.bus import BusFault, CalibrationError
    from control.hardware.calibrate import calibrate
    from control.hardware.config import ConfigError

    try:
        calibrate(args.config, ask=ask, buses=args.bus)
    except (ConfigError, BusFault, CalibrationError) as e:
        raise UsageError(str(e)) from None
    return 0
