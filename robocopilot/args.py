"""Argument types and the usage error shared by every `robocopilot` subcommand."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


class UsageError(Exception):
    """A bad argument or environment: reported as one line, exit status 2."""


def _whole_number(text: str, minimum: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must {what}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _whole_number(text, 1, "be at least 1")


def non_negative_int(text: str) -> int:
    return _whole_number(text, 0, "not be negative")


def seed(text: str) -> int:
    return non_negative_int(text)


def image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 96x96, got {text!r}"
                                         ) from None
    if not (8 <= h <= 2048 and 8 <= w <= 2048):
        raise argparse.ArgumentTypeError(f"image size out of range 8..2048: {text!r}")
    return h, w


def port(text: str) -> int:
    value = positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"not a TCP port: {value}")
    return value


def rate(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive_float(text: str) -> float:
    value = rate(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def unit_interval(text: str) -> float:
    value = rate(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text!r}")
    return value


def round_and_policy(text: str) -> tuple[Path, Path]:
    """ROUND_DIR=CHECKPOINT: a round's episodes and the policy that drove them."""
    folder, sep, checkpoint = text.partition("=")
    if not sep or not folder or not checkpoint:
        raise argparse.ArgumentTypeError(f"expected ROUND_DIR=CHECKPOINT, got {text!r}")
    return Path(folder), Path(checkpoint)


OBS_HELP = ("what the policy observes: state (the simulator's object poses; simulation "
            "only) or cameras (the wrist cameras and the robot's own joints: what the real "
            "robot has)")


def add_obs(parser: argparse.ArgumentParser, default: str | None = "state",
            hand_features: bool = False) -> None:
    """The one switch of what a trained policy observes (learning.config.OBSERVATIONS);
    ``hand_features``: for a command that trains, also `--hand-features`."""
    parser.add_argument("--obs", choices=("state", "cameras"), default=default,
                        help=OBS_HELP)
    if hand_features:
        parser.add_argument("--hand-features", action="store_true",
                            help="also observe the hands' poses, from the joints, and each "
                                 "object relative to each hand (learning.hand_features)")


def add_scratch_epochs(parser: argparse.ArgumentParser) -> None:
    """`--scratch-epochs`: the from-scratch trainings' step rule (learning.config.StepRule)."""
    parser.add_argument("--scratch-epochs", type=positive_float, default=None,
                        help="from-scratch trainings (warm-up, Batched DAgger, Offline BC) take "
                             "this many epochs over their labelled steps where that is more "
                             "than --steps (at most 10 times it); default: --steps whatever "
                             "the set's size")
