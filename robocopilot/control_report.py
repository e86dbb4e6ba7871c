"""`robocopilot control`: the control process headless, on the simulation or the CAN buses.

Its flags are generated (tyro) from `control.process.ControlProcessConfig`, the config the
process is built from everywhere; this module only parses, builds, runs and reports."""

from __future__ import annotations

import json
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.table import Table

from control.process import ControlProcessConfig
from robocopilot.args import UsageError

if TYPE_CHECKING:
    from control.policy.runner import Policy
    from control.process import ControlProcess
    from control.tasks.evaluation import EpisodeResult


@dataclass(frozen=True)
class ControlCommand(ControlProcessConfig):
    json: bool = False
    """print one JSON object last"""


def parse(argv: Sequence[str]) -> ControlCommand:
    """The command's flags, generated from the config's fields and their comments."""
    import argparse

    import tyro
    from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

    from robocopilot.args import image_size

    registry = ConstructorRegistry()

    @registry.primitive_rule
    def _height_by_width(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type != tuple[int, int]:
            return None

        def parse_size(args: list[str]) -> tuple[int, int]:
            try:
                return image_size(args[0])
            except argparse.ArgumentTypeError as exc:
                raise ValueError(str(exc)) from None

        return PrimitiveConstructorSpec(
            nargs=1, metavar="HxW", instance_from_str=parse_size,
            is_instance=lambda v: isinstance(v, tuple),
            str_from_instance=lambda v: [f"{v[0]}x{v[1]}"])

    return tyro.cli(ControlCommand, args=list(argv), prog="robocopilot control",
                    description="run the control process headless (simulation or the robot's "
                                "CAN buses)", registry=registry)


def _load_checkpoint(path: Path, doubt_samples: int) -> Policy:
    from control.process import BuildError
    from learning.checkpoint import CheckpointError
    from learning.policy_adapter import load_policy

    try:
        return load_policy(path, doubt_samples=doubt_samples)
    except CheckpointError as exc:
        raise BuildError(f"--policy {str(path)!r}: {exc}") from None


def run(argv: Sequence[str]) -> int:
    import control  # noqa: F401  (chooses the offscreen GL backend before MuJoCo loads)
    from control.process import BuildError, build_control_process

    args = parse(argv)
    try:
        process = build_control_process(args, load_checkpoint=_load_checkpoint)
    except BuildError as exc:
        raise UsageError(str(exc)) from None
    c, session = process.config, process.session
    for path in process.recovered:
        print(f"recovered partial episode {path.name}", file=sys.stderr)
    if session.viser_url is not None:
        print(f"3D view: {session.viser_url}", file=sys.stderr)
    process.start()
    if c.operator == "keyboard":
        from control.operators.inputs import keyboard_thread

        keyboard_thread(session.bus)
        print("keys: g start · t take over · r release · s save · d discard · x reset · "
              "space e-stop", file=sys.stderr)
    rows: list[EpisodeResult] = []
    err = Console(stderr=True)
    try:
        if process.link is not None:
            print(f"serving {c.server} as robot {c.robot_name!r}; Ctrl-C stops",
                  file=sys.stderr)
        stop = threading.Event()

        def show(e: EpisodeResult) -> None:
            rows.append(e)
            err.print(f"episode seed {e.seed}: {'success' if e.success else 'failure'}, "
                      f"{e.steps} steps, {e.human_steps} by the person, "
                      f"{e.interventions} interventions")

        try:
            process.run(show, stop)
        except KeyboardInterrupt:
            if process.link is None:
                raise
            stop.set()
    finally:
        process.close()
    _report(args, process, rows)
    return 0


def _report(args: ControlCommand, process: ControlProcess, rows: list[EpisodeResult]
            ) -> None:
    session = process.session
    table = Table(title=f"robocopilot control · {args.task} · {args.backend} · operator "
                        f"{args.operator}"
                        + (f" · policy {args.policy}" if args.policy else " · teleoperation"))
    for col in ("seed", "steps", "human steps", "interventions", "success", "subtasks",
                "sim s", "wall s"):
        table.add_column(col, justify="right")
    for e in rows:
        table.add_row(str(e.seed), str(e.steps), str(e.human_steps), str(e.interventions),
                      "yes" if e.success else "no", "".join("✓" if s else "·" for s in e.subtasks),
                      f"{e.sim_time:.1f}", f"{e.wall_time:.1f}")
    console = Console()
    console.print(table)
    m = session.metrics()
    pacing = "real time" if session.config.realtime else "headless, as fast as the CPU allows"
    console.print(
        f"joint loop ({pacing}): {m.cycles} cycles at {1 / m.period_s:.0f} Hz nominal · ran "
        f"{m.achieved_hz:.0f} Hz · jitter p50/p99/max {m.jitter_p50_ms:.3f}/"
        f"{m.jitter_p99_ms:.3f}/{m.jitter_max_ms:.3f} ms · overruns {m.overruns} · compute "
        f"mean/p99/max {m.compute_mean_frac:.0%}/{m.compute_p99_frac:.0%}/"
        f"{m.compute_max_frac:.0%} of the period")
    if args.json:
        episodes = [{"seed": e.seed, "steps": e.steps, "human_steps": e.human_steps,
                     "interventions": e.interventions, "success": e.success,
                     "subtasks": list(e.subtasks), "sim_time": e.sim_time,
                     "wall_time": e.wall_time, "saved": e.saved, "alerts": list(e.alerts)}
                    for e in rows]
        out = {"task": args.task, "operator": args.operator, "policy": args.policy,
               "episodes": episodes, "loop": m.to_dict()}
        sys.stdout.write(json.dumps(out) + "\n")

