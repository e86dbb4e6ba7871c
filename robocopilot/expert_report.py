"""`robocopilot expert`: the scripted expert over N seeded episodes, as a table (and JSON)."""

from __future__ import annotations

import argparse
import json
import sys

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from robocopilot.args import UsageError


def run(args: argparse.Namespace) -> int:
    import control  # noqa: F401  (chooses the offscreen GL backend before MuJoCo loads)

    try:
        import mujoco  # noqa: F401  (MuJoCo loads its GL backend, MUJOCO_GL, on import)
    except Exception as exc:  # a broken GL stack fails in many ways, all of them fatal here
        raise UsageError(f"MuJoCo cannot start its renderer backend: {exc!r}") from None
    from control.sim.backend import RendererUnavailableError
    from control.tasks import TASKS
    from control.tasks.env import EnvConfig
    from control.tasks.evaluation import run_expert_episodes, summarize

    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    config = EnvConfig(image_size=args.cameras)
    err = Console(stderr=True)
    with Progress(TextColumn(f"[bold]{args.task}[/] expert"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[wins]} ok"), TimeElapsedColumn(), console=err,
                  transient=True) as progress:
        bar = progress.add_task("episodes", total=args.episodes, wins=0)
        wins = 0

        def tick(result: object) -> None:
            nonlocal wins
            wins += bool(getattr(result, "success", False))
            progress.update(bar, advance=1, wins=wins)

        try:
            results = run_expert_episodes(args.task, args.episodes, args.seed, args.split,
                                          args.perturb, config, on_episode=tick)
        except RendererUnavailableError as exc:
            raise UsageError(f"wrist cameras need offscreen rendering: {exc}") from None
    summary = summarize(args.task, args.split, results, args.perturb)
    lo, hi = summary.success_ci95
    table = Table(title=f"{args.task} · scripted expert · {args.split} placements"
                  + (" · perturbed" if args.perturb else ""))
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row("episodes", str(summary.episodes))
    table.add_row("success", f"{summary.success_rate:.1%}  (95 % CI {lo:.1%}–{hi:.1%})")
    for name, rate in summary.subtask_rates.items():
        table.add_row(f"  subtask {name}", f"{rate:.1%}")
    table.add_row("mean episode length", f"{summary.mean_steps:.1f} steps")
    table.add_row("sim time / wall time", f"{summary.sim_wall_factor:.1f}×")
    Console().print(table)
    if args.json:
        out = summary.to_dict()
        out["episodes_detail"] = [
            {"seed": r.seed, "success": r.success, "subtasks": list(r.subtasks),
             "steps": r.steps, "info": r.info} for r in results]
        sys.stdout.write(json.dumps(out) + "\n")
    return 0
