"""`robocopilot teach`: the table a round at a time, results JSON and a plot."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from learning.dagger import Row, TeachResult

METHOD_NAMES = {"continual": "Continual DAgger", "batched": "Batched DAgger",
                "offline": "Offline BC"}
SHORT_NAMES = {"continual": "continual", "batched": "batched", "offline": "offline BC"}


def row_cells(row: Row) -> list[str]:
    low, high = row.success_ci95
    per_episode = row.interventions_per_episode
    return [SHORT_NAMES[row.method], "warm-up" if row.round == 0 else str(row.round),
            str(row.trajectories), f"{row.human_fraction:.0%}",
            "–" if per_episode is None else f"{per_episode:.2f}",
            f"{row.collection_success:.0%}", str(row.human_steps_total),
            f"{row.success:.0%} [{low:.0%}–{high:.0%}]",
            " ".join(f"{k} {v:.0%}" for k, v in row.subtasks.items()), f"{row.train_seconds:.0f}"]


# Of the round's new episodes: the operator's share of steps, take-overs per episode and
# success with the operator's help; then the whole training set's operator steps, and the
# trained policy on its own: success with its 95 % interval and per subtask.
COLUMNS = ("method", "round", "traj.", "op. share", "take-overs/ep", "success w/ op.",
           "op. steps", "success [95 % CI]", "subtasks", "train s")


def table(result: TeachResult) -> Table:
    c = result.config
    t = Table(title=f"robocopilot teach · {c.task} · warm-up {c.warmup} · rounds of "
                    f"{', '.join(map(str, c.sizes()))} · evaluated on {c.eval_episodes} "
                    f"{c.eval_split} seeds")
    for col in COLUMNS:
        t.add_column(col, justify="right")
    for row in result.rows:
        t.add_row(*row_cells(row))
    return t


def plot(result: TeachResult, path: Path) -> None:
    """Success (with its interval) against trajectories per method, and the operator's
    share of the steps in each round's new data."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for method, name in METHOD_NAMES.items():
        rows = [r for r in result.rows if r.method == method]
        if not rows:
            continue
        x = [r.trajectories for r in rows]
        y = [r.success for r in rows]
        err = [[r.success - r.success_ci95[0] for r in rows],
               [r.success_ci95[1] - r.success for r in rows]]
        left.errorbar(x, y, yerr=err, marker="o", capsize=3, label=name)
    left.set(xlabel="trajectories trained on", ylabel="success, policy alone", ylim=(-0.02, 1.02),
             title=f"{result.config.task}: success (95 % interval)")
    left.legend()
    continual = [r for r in result.rows if r.method == "continual"]
    right.bar([r.round for r in continual], [r.human_fraction for r in continual])
    right.set(xlabel="round (0: warm-up demonstrations)", ylabel="share of steps by the operator",
              ylim=(0, 1.05), title="operator's share of each round's new data",
              xticks=[r.round for r in continual])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from learning.config import CONFIGS, StepRule, observing
    from learning.dagger import TeachConfig, teach

    overrides: dict[str, object] = {"device": args.device,
                                    "policy_step_weight": args.policy_step_weight,
                                    "blend_rule": args.blend_rule,
                                    "recovery_weight": args.recovery_weight}
    if args.steps is not None:
        overrides["steps"] = args.steps
    train = observing(CONFIGS[args.config](**overrides), args.obs, args.hand_features)
    c = TeachConfig(task=args.task, warmup=args.warmup, rounds=args.rounds,
                    episodes_per_round=args.episodes_per_round,
                    eval_episodes=args.eval_episodes, eval_split=args.eval_split, seed=args.seed,
                    train=train,
                    finetune_steps=args.finetune_steps,
                    finetune_lr=args.finetune_lr,
                    baselines=args.baselines, workers=args.workers,
                    doubt_samples=args.doubt_samples,
                    scratch_rule=None if args.scratch_epochs is None
                    else StepRule.at_least(train.steps, args.scratch_epochs))
    err = Console(stderr=True)
    out = Path(args.out)

    def on_row(row: Row) -> None:
        err.print(" · ".join(f"{k} {v}" for k, v in zip(COLUMNS, row_cells(row), strict=True)))

    result = teach(c, out, say=lambda line: err.print(line, highlight=False), on_row=on_row)
    plot(result, out / "teach.png")
    (err if args.json else Console()).print(table(result))  # stdout stays JSON
    err.print(f"results: {out / 'teach.json'} · plot: {out / 'teach.png'}")
    if args.json:
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    return 0
