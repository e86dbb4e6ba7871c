"""`robocopilot` subcommands. Each imports its part of the system lazily, so a command only
pays for (and only needs) what it uses; nothing imports this module."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path


class UsageError(Exception):
    """A bad argument or environment: reported as one line, exit status 2."""


def _cmd_urdf(args: argparse.Namespace) -> int:
    from control.robot import models

    robot = models.leader() if args.leader else models.follower()
    text = models.urdf_string(robot)
    if args.out is None:
        sys.stdout.write(text)
    else:
        models.write_urdf(robot, Path(args.out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robocopilot", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    urdf = sub.add_parser("urdf", help="print or write the robot's URDF (the model's source)")
    urdf.add_argument("--leader", action="store_true", help="the leader device, not the robot")
    urdf.add_argument("--out", help="write to this file instead of stdout")
    urdf.set_defaults(func=_cmd_urdf)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except UsageError as exc:
        print(f"robocopilot {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
