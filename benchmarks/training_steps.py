"""Success against training steps, from scratch, on the experiment's own data: what the
paper experiment's step rule is measured on, and the cost of its evaluation.

Two training sets of a task (``--task``, default `pick`), collected as the experiment's
seed collects them: the 10 warm-up demonstrations (every budget's smallest set) and 40
demonstrations (Offline BC's largest). Each is trained once from scratch for ``--steps``
with the EMA weights written at every ``--at`` step, and every snapshot is evaluated on the
experiment's held-out test placements. A snapshot of a longer run is not a shorter run (its
learning rate has not decayed yet), so where the curve has flattened a run of that length
does at least as well.

The baseline of the evaluation, measured in the same run on the same checkpoint and
seeds: one episode at a time per process (as evaluation ran before), against all of a
process's episodes side by side with one forward pass for them (`learning.inference_batch`).

Usage: python benchmarks/training_steps.py [--task pick] [--work DIR] [--out benchmarks/results]
       [--steps 3000] [--at 250,500,...] [--data 10,40] [--down-dims 64,128] [--hand-features]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.table import Table

from learning.config import small_config
from learning.dagger import TeachConfig, collect
from learning.evaluate import evaluate
from learning.experiment import machine
from learning.rollouts import RolloutSpec
from learning.train import snapshot_path, train


def _demos(c: TeachConfig, work: Path, name: str, seeds: range, say: Console) -> Path:
    spec = RolloutSpec(c.task, None, "train", "simulated", work / name, c.operator,
                       round_id=name)
    collect(spec, seeds, c.workers, lambda line: None)
    say.print(f"{name}: {len(seeds)} demonstrations")
    return work / name


def _evaluate(checkpoint: Path, c: TeachConfig, side_by_side: int | None = None
              ) -> tuple[dict[str, object], float]:
    seeds = c.seeds("eval", c.eval_episodes)
    start = time.perf_counter()
    summary = evaluate(checkpoint, c.task, c.eval_episodes, seeds.start, "test", c.workers,
                       side_by_side=side_by_side)
    return summary.to_dict(), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick", help="pick, transport or kitchen")
    parser.add_argument("--work", type=Path, default=Path("runs/training-steps"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--at", default="250,500,1000,1500,2000,3000")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--down-dims", default=None,
                        help="U-Net channels per level, e.g. 64,128 (default: the small config's)")
    parser.add_argument("--hand-features", action="store_true",
                        help="the policy also observes the hands' poses (learning.hand_features)")
    parser.add_argument("--data", default="10,40", help="training sets: 10 and/or 40 demos")
    parser.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                        help="also evaluate the 10-demonstration policy one episode at a time")
    args = parser.parse_args()
    console = Console()
    at = sorted({int(s) for s in args.at.split(",")} | {args.steps})
    train_config = small_config(steps=args.steps)
    if args.down_dims:
        dims = tuple(int(d) for d in args.down_dims.split(","))
        train_config = replace(train_config, policy=replace(train_config.policy, down_dims=dims))
    if args.hand_features:
        train_config = replace(train_config,
                               policy=replace(train_config.policy, hand_features=True))
    net = "-".join(str(d) for d in train_config.policy.down_dims)
    net += "-hands" if args.hand_features else ""
    c = TeachConfig(task=args.task, seed=args.seed, eval_episodes=args.eval_episodes,
                    train=train_config)
    # pick's results keep the names they were first written under
    stem = "training_steps" + ("" if args.task == "pick" else f"-{args.task}") + f"-{net}"
    work = args.work / args.task / f"seed-{args.seed}"
    warm = _demos(c, work, "round-00", c.seeds("warmup", 10), console)
    extra = _demos(c, work, "offline", c.seeds("offline", 30), console)
    results_path = args.out / f"{stem}.json"
    sets = {"10": ("10 demonstrations", [warm]), "40": ("40 demonstrations", [warm, extra])}
    rows: list[dict[str, object]] = []
    baseline: dict[str, object] = {}
    for name, folders in (sets[k] for k in args.data.split(",")):
        out = work / f"{name.split()[0]}-demos-{net}.pt"
        if not out.is_file():
            result = train(folders, c.train, out, seed=args.seed, progress_bar=True,
                           snapshots=at[:-1])
            train_seconds = result.seconds
        else:
            from learning.checkpoint import load_checkpoint

            train_seconds = float(load_checkpoint(out).training["seconds"])
        console.print(f"{name}: {args.steps} steps in {train_seconds:.0f} s "
                      f"({train_seconds / args.steps:.3f} s a step)")
        for step in at:
            checkpoint = out if step == args.steps else snapshot_path(out, step)
            summary, seconds = _evaluate(checkpoint, c)
            rows.append({"data": name, "net": net, "steps": step,
                         "success": summary["success_rate"],
                         "ci95": summary["success_ci95"],
                         # a multi-stage task fails whole long before it fails every stage
                         "subtasks": summary["subtask_rates"], "eval_seconds": seconds,
                         "train_seconds_per_step": train_seconds / args.steps})
            stages = " ".join(f"{k} {v:.0%}" for k, v in summary["subtask_rates"].items())
            console.print(f"{name} at {step} steps: {summary['success_rate']:.0%} "
                          f"{summary['success_ci95']}, {stages} ({seconds:.0f} s to evaluate)")
            if name.startswith("10") and step == args.steps and args.baseline:
                one, one_seconds = _evaluate(checkpoint, c, side_by_side=1)
                baseline = {"checkpoint": str(checkpoint.name), "episodes": c.eval_episodes,
                            "one_at_a_time": {"success": one["success_rate"],
                                              "seconds": one_seconds},
                            "side_by_side": {"success": summary["success_rate"],
                                             "seconds": seconds}}
            args.out.mkdir(parents=True, exist_ok=True)
            results_path.write_text(json.dumps({"machine": machine(), "config": c.to_dict(),
                                                "rows": rows,
                                                "evaluation": baseline}, indent=1) + "\n")

    table = Table(title=f"{args.task}, U-Net {net}: success on {c.eval_episodes} held-out "
                        "placements against training steps")
    for col in ("data", "steps", "success [95 % CI]", "subtasks", "eval s", "train s/step"):
        table.add_column(col)
    for r in rows:
        lo, hi = r["ci95"]  # type: ignore[misc]
        stages = r["subtasks"].items()  # type: ignore[attr-defined]
        table.add_row(str(r["data"]), str(r["steps"]),
                      f"{r['success']:.0%} [{lo:.0%}–{hi:.0%}]",
                      " ".join(f"{k} {v:.0%}" for k, v in stages),
                      f"{r['eval_seconds']:.0f}", f"{r['train_seconds_per_step']:.3f}")
    console.print(table)
    if baseline:
        e = baseline
        console.print(f"evaluation of {e['checkpoint']}, {e['episodes']} episodes: "
                      f"one at a time {e['one_at_a_time']}, side by side {e['side_by_side']}")
    _plot(rows, args.out / f"{stem}.png", args.task)


def _plot(rows: list[dict[str, object]], path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in dict.fromkeys(f"{r['data']}, U-Net {r['net']}" for r in rows):
        mine = [r for r in rows if f"{r['data']}, U-Net {r['net']}" == name]
        steps = [r["steps"] for r in mine]
        success = [float(r["success"]) for r in mine]  # type: ignore[arg-type]
        # (Wilson bounds can sit a rounding error past the rate itself.)
        lo = [max(0.0, s - r["ci95"][0]) for s, r in zip(success, mine, strict=True)]  # type: ignore[index]
        hi = [max(0.0, r["ci95"][1] - s) for s, r in zip(success, mine, strict=True)]  # type: ignore[index]
        ax.errorbar(steps, success, yerr=[lo, hi], marker="o", capsize=3, label=name)
    ax.set_xlabel("training steps (snapshots of one run)")
    ax.set_ylabel("success, held-out placements")
    ax.set_ylim(0, 1)
    ax.legend()
    ax.set_title(f"{task}, from scratch (small config but the U-Net)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
