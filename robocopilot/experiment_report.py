"""`robocopilot experiment paper`: the paper's simulation table for one task — results
JSON, a plot of success against trajectories per method, and markdown tables."""

from __future__ import annotations

import argparse
import json
import sys
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from robocopilot.args import UsageError, add_obs, add_scratch_epochs, positive_int

if TYPE_CHECKING:
    from learning.experiment import ExperimentResult

METHODS = {"offline": "Offline BC", "continual": "Continual DAgger",
           "batched": "Batched DAgger"}


def add_commands(sub: Any) -> None:
    exp = sub.add_parser("experiment", help="reproduce the paper's experiments in simulation")
    which = exp.add_subparsers(dest="experiment", required=True)
    p = which.add_parser("paper", help="Offline BC, Continual and Batched DAgger at the same "
                         "trajectory budgets, over seeds, on held-out placements")
    p.add_argument("--task", required=True)
    p.add_argument("--seeds", type=positive_int, default=3)
    p.add_argument("--budgets", type=_budgets, default=(10, 15, 20, 30, 40),
                   help="trajectories, comma-separated, rising; the first is the warm-up "
                        "(default 10,15,20,30,40)")
    p.add_argument("--eval-episodes", type=positive_int, default=50,
                   help="per policy, on held-out placements")
    p.add_argument("--config", choices=("small", "paper"), default="small")
    p.add_argument("--steps", type=positive_int, help="from-scratch training steps")
    add_scratch_epochs(p)
    p.add_argument("--finetune-steps", type=positive_int,
                   help="Continual DAgger's steps per round (default: a third of --steps)")
    p.add_argument("--workers", type=positive_int, default=2, help="parallel processes")
    p.add_argument("--parallel", type=positive_int, default=1,
                   help="trainings at once: beyond 1, Batched DAgger's and Offline BC's run "
                        "beside the Continual chain (the same results, sooner)")
    p.add_argument("--device", default="auto", help="training device: auto, cpu or cuda[:N]")
    p.add_argument("--out", type=Path, default=None,
                   help="results: the report, and a record of each finished seed, which is "
                        "not run again (default runs/experiment-TASK)")
    p.add_argument("--work", type=Path, default=None,
                   help="the seeds' episodes and checkpoints, where a stopped seed resumes "
                        "(default: --out); a finished seed's can be deleted")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    add_obs(p, hand_features=True)
    p.set_defaults(func=_cmd_paper)


def _budgets(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of integers: {text!r}") from None
    if len(values) < 2 or values[0] < 1 or any(b <= a for a, b in pairwise(values)):
        raise argparse.ArgumentTypeError(
            f"budgets must be at least two rising positive counts, got {text!r}")
    return values


def _cmd_paper(args: argparse.Namespace) -> int:
    from control.tasks import TASKS
    from learning.config import CONFIGS, StepRule, observing
    from learning.dagger import TeachResult
    from learning.experiment import (
        ExperimentConfig,
        ExperimentResult,
        WallClock,
        aggregate,
        run,
    )

    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    from learning.experiment import TABLE_BLEND_RULE

    overrides: dict[str, object] = {"device": args.device, "blend_rule": TABLE_BLEND_RULE}
    if args.steps is not None:
        overrides["steps"] = args.steps
    train = observing(CONFIGS[args.config](**overrides), args.obs, args.hand_features)
    c = ExperimentConfig(task=args.task, seeds=args.seeds, budgets=args.budgets,
                         eval_episodes=args.eval_episodes, train=train,
                         finetune_steps=args.finetune_steps, workers=args.workers,
                         scratch_rule=None if args.scratch_epochs is None
                         else StepRule.at_least(train.steps, args.scratch_epochs),
                         parallel=args.parallel)
    out: Path = args.out or Path("runs") / f"experiment-{args.task}"
    err = Console(stderr=True)
    clock = WallClock(out)

    def say(line: str) -> None:
        err.print(line, highlight=False)
        clock.save()

    done: list[TeachResult] = []
    records: list[dict[str, Any]] = []

    def seed_done(seed: int, result: TeachResult, record: dict[str, Any]) -> None:
        # The whole table takes many hours: the seeds finished so far are reported as they
        # finish, so the trend can be read (and is kept) before the last seed is done.
        err.print(f"seed {seed + 1}/{c.seeds} done")
        done.append(result)
        records.append(record)
        if len(done) < c.seeds:
            write_report(out, ExperimentResult(
                c, aggregate(done), list(done), clock.this_invocation(),
                sorted({r["machine"] for r in records}), list(records)), clock.save())

    try:
        result = run(c, out, say=say, on_seed=seed_done, work=args.work)
    except ValueError as e:
        raise UsageError(str(e)) from None
    data = write_report(out, result, clock.save())
    (err if args.json else Console()).print(table(data))
    err.print(f"results: {out / 'results.json'} · table: {out / 'table.md'} · plot: "
              f"{out / 'experiment.png'}")
    if args.json:
        sys.stdout.write(json.dumps(data) + "\n")
    return 0


def write_report(out: Path, result: ExperimentResult, wall_seconds: float) -> dict[str, Any]:
    """results.json, table.md and experiment.png for the seeds in ``result`` (all of them,
    or those finished so far)."""
    from learning.experiment import machine

    data = {**result.to_dict(), "wall_seconds_total": wall_seconds, "machine": machine(),
            "seeds_done": len(result.runs)}
    (out / "results.json").write_text(json.dumps(data, indent=1))
    plot(data, out / "experiment.png")
    (out / "table.md").write_text(markdown(data))
    return data


def _seeds(data: dict[str, Any]) -> str:
    total, done = data["config"]["seeds"], data["seeds_done"]
    return f"{total} seed(s)" if done >= total else f"{done} of {total} seeds (in progress)"


def _cells(data: dict[str, Any], method: str) -> list[dict[str, Any]]:
    return [c for c in data["cells"] if c["method"] == method]


def _pm(cell: dict[str, Any]) -> str:
    if cell["seeds"] < 2:
        return f"{cell['success_mean']:.0%}"
    return f"{cell['success_mean']:.0%} ± {cell['success_stderr']:.0%}"


def table(data: dict[str, Any]) -> Table:
    c = data["config"]
    budgets = c["budgets"]
    t = Table(title=f"robocopilot experiment paper · {c['task']} · success ± standard error "
                    f"over {_seeds(data)} · {c['eval_episodes']} held-out episodes each")
    t.add_column("method")
    for b in budgets:
        t.add_column(str(b), justify="right")
    for method, name in METHODS.items():
        by_budget = {cell["trajectories"]: cell for cell in _cells(data, method)}
        t.add_row(name, *(_pm(by_budget[b]) if b in by_budget else "–" for b in budgets))
    return t


def markdown(data: dict[str, Any]) -> str:
    """The success table, then the paper's kitchen-style table: at every budget, each
    method's share of human-driven steps, dataset size and per-subtask success."""
    c = data["config"]
    budgets = c["budgets"]
    lines = [f"**{c['task']}**: success ± standard error over {_seeds(data)}, "
             f"{c['eval_episodes']} held-out episodes per policy; "
             f"{'; '.join(data['machines'] or [data['machine']])}; "
             f"wall time {data['wall_seconds_total'] / 3600:.1f} h.", "",
             *[f"- seed {r['seed']}: {r['machine']}"
               + (f", {r['wall_seconds'] / 60:.0f} min" if r.get("wall_seconds") else "")
               for r in data.get("seeds", [])], "",
             "| method | " + " | ".join(f"{b} traj." for b in budgets) + " |",
             "|---" * (len(budgets) + 1) + "|"]
    for method, name in METHODS.items():
        by_budget = {cell["trajectories"]: cell for cell in _cells(data, method)}
        lines.append(f"| {name} | " + " | ".join(
            _pm(by_budget[b]) if b in by_budget else "–" for b in budgets) + " |")
    subtasks = sorted({k for cell in data["cells"] for k in cell["subtasks"]})
    lines += ["", "| method | traj. | human steps | transitions | success | "
              + " | ".join(subtasks) + " |", "|---" * (5 + len(subtasks)) + "|"]
    for method, name in METHODS.items():
        for cell in _cells(data, method):
            lines.append(f"| {name} | {cell['trajectories']} | {cell['human_fraction']:.0%} | "
                         f"{cell['transitions']:.0f} | {_pm(cell)} | " + " | ".join(
                             f"{cell['subtasks'].get(k, 0.0):.0%}" for k in subtasks) + " |")
    return "\n".join(lines) + "\n"


def plot(data: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, name in METHODS.items():
        cells = _cells(data, method)
        ax.errorbar([c["trajectories"] for c in cells], [c["success_mean"] for c in cells],
                    yerr=[c["success_stderr"] for c in cells], marker="o", capsize=3,
                    label=name)
    c = data["config"]
    ax.set(xlabel="trajectories", ylabel="success on held-out placements",
           ylim=(-0.02, 1.02), xticks=c["budgets"],
           title=f"{c['task']}: mean ± s.e. over {_seeds(data)}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
