"""`robocopilot train`, `evaluate` and `worker`: the learning package's commands."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robocopilot.args import (
    UsageError,
    add_obs,
    add_scratch_epochs,
    non_negative_int,
    positive_float,
    positive_int,
    round_and_policy,
    seed,
    unit_interval,
)

if TYPE_CHECKING:
    from control.tasks.evaluation import EpisodeResult


def add_commands(sub: Any) -> None:
    p = sub.add_parser("train", help="train a diffusion policy on recorded episodes",
                       epilog="On several GPUs: torchrun --standalone --nproc-per-node N -m "
                              "robocopilot.cli train ... (data-parallel; the global batch "
                              "stays --batch-size)")
    p.add_argument("--episodes", type=Path, action="append", required=True,
                   help="an episode directory or a directory of them (repeatable)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write")
    p.add_argument("--init", type=Path, help="fine-tune this checkpoint")
    p.add_argument("--config", choices=("small", "paper"), default="small")
    p.add_argument("--steps", type=positive_int)
    p.add_argument("--batch-size", type=positive_int)
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    add_label_rules(p)
    p.add_argument("--config-file", type=Path,
                   help="a whole training config as JSON (overrides --config, --steps, "
                        "--batch-size, --device, --blend-rule)")
    p.add_argument("--progress-lines", action="store_true",
                   help="one JSON line per step on stdout instead of a progress bar")
    add_obs(p, hand_features=True)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="run a checkpoint in simulation")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=positive_int, default=10)
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--workers", type=positive_int, default=2, help="parallel processes")
    p.add_argument("--ddim-steps", type=positive_int, help="default: the checkpoint's")
    p.add_argument("--episode-seconds", type=float,
                   help="end each episode after this much simulated time (default: the "
                        "task's own limit)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_obs(p, default=None)  # the checkpoint says; given, it must agree
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("teach", help="teach a task with the simulated operator in the loop "
                       "(warm-up demonstrations, BC, Continual DAgger rounds)")
    p.add_argument("--task", required=True)
    p.add_argument("--warmup", type=positive_int, default=10, help="K demonstrations first")
    p.add_argument("--rounds", type=non_negative_int, default=2)
    p.add_argument("--episodes-per-round", type=positive_int, default=10)
    p.add_argument("--eval-episodes", type=positive_int, default=20)
    p.add_argument("--eval-split", choices=("train", "test"), default="train")
    p.add_argument("--config", choices=("small", "paper"), default="small")
    p.add_argument("--steps", type=positive_int, help="warm-up and from-scratch training steps")
    add_scratch_epochs(p)
    p.add_argument("--finetune-steps", type=positive_int,
                   help="steps per round (default: a third of --steps)")
    p.add_argument("--finetune-lr", type=float, help="default: the training config's")
    p.add_argument("--policy-step-weight", type=float, default=0.0,
                   help="loss weight of steps the policy drove (default 0: the person's "
                        "labels alone, as HG-DAgger)")
    add_label_rules(p)
    p.add_argument("--baselines", action="store_true",
                   help="also Batched DAgger and Offline BC at the same trajectory counts")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--workers", type=positive_int, default=2, help="parallel processes")
    p.add_argument("--doubt-samples", type=positive_int, default=1,
                   help="record the policy's doubt in the rounds (spread of this many sampled "
                        "chunks) and calibrate the copilot's help threshold from the take-overs")
    p.add_argument("--device", default="auto", help="training device: auto, cpu or cuda[:N]")
    add_obs(p, hand_features=True)
    p.add_argument("--out", type=Path, default=Path("runs/teach"),
                   help="where episodes, checkpoints and results go (a stopped run resumes)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_cmd_teach)

    p = sub.add_parser("calibrate-help", help="the doubt threshold above which the copilot "
                       "asks for help, from where operators took over in recorded episodes")
    p.add_argument("--episodes", type=Path, action="append", required=True,
                   help="DAgger episodes recorded with the policy's doubt (repeatable)")
    p.add_argument("--window", type=float, default=1.0,
                   help="s before a take-over in which a request counts as right")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_calibrate_help)

    p = sub.add_parser("help-signals", help="which signal should make the copilot ask for "
                       "help: candidates on recorded DAgger rounds, calibrated, then measured "
                       "on held-out rounds (ROC)")
    p.add_argument("--calibration", type=round_and_policy, action="append", required=True,
                   metavar="ROUND_DIR=CHECKPOINT",
                   help="a round's episodes and the policy that drove them (repeatable)")
    p.add_argument("--held-out", type=round_and_policy, action="append", required=True,
                   metavar="ROUND_DIR=CHECKPOINT")
    p.add_argument("--window", type=positive_float, default=2.0,
                   help="s before a take-over in which a request counts as right")
    p.add_argument("--max-false-alarms", type=unit_interval, default=0.10)
    p.add_argument("--samples", type=positive_int, default=4,
                   help="chunks sampled per step for the spread")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", type=Path, required=True,
                   help="signals (kept: a stopped run goes on), results.json, roc.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_help_signals)

    p = sub.add_parser("worker", help="train jobs from the server's queue")
    p.add_argument("--server", required=True, help="e.g. http://127.0.0.1:8420")
    p.add_argument("--token", default=os.environ.get("ROBOCOPILOT_WORKER_TOKEN"),
                   help="a worker token (default: ROBOCOPILOT_WORKER_TOKEN)")
    p.add_argument("--name", help="default: host-pid")
    p.add_argument("--workdir", type=Path, help="download cache and job scratch")
    p.add_argument("--poll", type=float, default=5.0, help="seconds between empty claims")
    p.add_argument("--ranks", type=positive_int,
                   help="training processes per job, data-parallel under torchrun (default: "
                        "one per GPU; on CPU, gloo processes)")
    p.set_defaults(func=_cmd_worker)


def add_label_rules(p: argparse.ArgumentParser) -> None:
    from learning.config import BLEND_RULES

    p.add_argument("--blend-rule", choices=BLEND_RULES, default="drop",
                   help="what a hand-over's blend steps (their actions a mix of the person's "
                        "and the policy's) weigh in training: drop (default) leaves them out, "
                        "weight counts them by the person's share, human as the person's")
    p.add_argument("--recovery-weight", type=unit_interval, default=1.0,
                   help="what a take-over's recovery steps weigh against its correction "
                        "steps: 1 (default) the same, 0 correction steps only")


def _cmd_train(args: argparse.Namespace) -> int:
    from learning.checkpoint import CheckpointError
    from learning.config import CONFIGS, TrainConfig, observing
    from learning.dataset import DatasetError
    from learning.distributed import world_size
    from learning.train import Progress, train

    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size))
                 if v is not None}
    config = CONFIGS[args.config](device=args.device, blend_rule=args.blend_rule,
                                  recovery_weight=args.recovery_weight, **overrides)
    if args.config_file is not None:
        try:
            config = TrainConfig.from_dict(json.loads(args.config_file.read_text()))
        except (OSError, ValueError, TypeError, KeyError) as e:
            raise UsageError(f"--config-file {args.config_file}: {e}") from None
    config = observing(config, args.obs, args.hand_features)
    main = os.environ.get("RANK", "0") == "0"  # under torchrun, rank 0 speaks for the run

    def line(p: Progress) -> None:
        print(json.dumps({"progress": {"step": p.step, "total": p.total, "loss": p.loss,
                                       "val_loss": p.val_loss}}), flush=True)

    try:
        result = train(args.episodes, config, args.out, init_checkpoint=args.init,
                       seed=args.seed, progress_bar=not args.progress_lines,
                       progress_callback=line if args.progress_lines and main else None)
    except (DatasetError, CheckpointError, ValueError) as e:
        raise UsageError(str(e)) from None
    if main:
        print(json.dumps({"checkpoint": str(result.checkpoint), "world_size": world_size(),
                          **result.metrics()}))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from control.tasks import TASKS
    from learning.checkpoint import CheckpointError, load_checkpoint
    from learning.evaluate import evaluate

    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    if args.episode_seconds is not None and not args.episode_seconds > 0:
        raise UsageError(f"--episode-seconds must be positive, got {args.episode_seconds}")
    try:
        observes = load_checkpoint(args.checkpoint).policy_config.obs
    except CheckpointError as e:
        raise UsageError(str(e)) from None
    if args.obs is not None and args.obs != observes:
        raise UsageError(f"{args.checkpoint} observes {observes}, not {args.obs}: it was "
                         f"trained with --obs {observes}")
    with _episode_bar(f"evaluating on {args.task}", args.episodes) as on_episode:
        summary = evaluate(args.checkpoint, args.task, args.episodes, args.seed, args.split,
                           args.workers, args.ddim_steps, on_episode=on_episode,
                           episode_seconds=args.episode_seconds)
    if args.json:
        print(json.dumps(summary.to_dict()))
        return 0
    low, high = summary.success_ci95
    print(f"{summary.task} ({summary.split}, {summary.episodes} episodes): success "
          f"{summary.success_rate:.0%} [95 % CI {low:.0%}–{high:.0%}], mean "
          f"{summary.mean_steps:.0f} steps")
    for name, rate in summary.subtask_rates.items():
        print(f"  {name}: {rate:.0%}")
    return 0


@contextmanager
def _episode_bar(what: str, total: int) -> Iterator[Callable[[EpisodeResult], None]]:
    """A live bar on stderr (stdout carries --json) over episodes as they end: done of
    total, the success so far, the time left."""
    from rich import progress
    from rich.console import Console

    bar = progress.Progress(progress.TextColumn("{task.description}"), progress.BarColumn(),
                            progress.MofNCompleteColumn(), progress.TextColumn("{task.fields[ok]}"),
                            progress.TimeRemainingColumn(), console=Console(stderr=True))
    task = bar.add_task(what, total=total, ok="")
    ended: list[bool] = []

    def on_episode(result: EpisodeResult) -> None:
        ended.append(result.success)
        bar.update(task, advance=1, ok=f"success {sum(ended)}/{len(ended)}")

    with bar:
        yield on_episode


def _cmd_teach(args: argparse.Namespace) -> int:
    from control.tasks import TASKS
    from learning.checkpoint import CheckpointError
    from learning.dataset import DatasetError
    from robocopilot import teach_report

    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    if not args.policy_step_weight >= 0:
        raise UsageError(f"--policy-step-weight cannot be negative, got {args.policy_step_weight}")
    if args.finetune_lr is not None and not args.finetune_lr > 0:
        raise UsageError(f"--finetune-lr must be positive, got {args.finetune_lr}")
    try:
        return teach_report.run(args)
    except (DatasetError, CheckpointError, ValueError) as e:
        raise UsageError(str(e)) from None


def _cmd_help_signals(args: argparse.Namespace) -> int:
    from learning.checkpoint import CheckpointError
    from learning.dataset import DatasetError
    from robocopilot import help_report

    for folder, checkpoint in [*args.calibration, *args.held_out]:
        if not folder.is_dir() or not checkpoint.is_file():
            raise UsageError(f"{folder}={checkpoint}: a round folder and a checkpoint file")
    try:
        return help_report.run(args)
    except (DatasetError, CheckpointError, ValueError) as e:
        raise UsageError(str(e)) from None


def _cmd_calibrate_help(args: argparse.Namespace) -> int:
    from learning.dataset import DatasetError
    from learning.doubt import calibrate

    if not args.window > 0:
        raise UsageError(f"--window must be positive, got {args.window}")
    try:
        c = calibrate(args.episodes, args.window)
    except (DatasetError, ValueError) as e:
        raise UsageError(str(e)) from None
    if args.json:
        print(json.dumps(c.to_dict()))
        return 0
    print(f"help threshold {c.threshold:.4f} rad: {c.recall:.0%} of {c.takeovers} take-overs "
          f"preceded by a request within {c.window:g} s; requests on {c.false_alarm_rate:.1%} "
          f"of the other {c.policy_steps} policy steps (robocopilot control --help-threshold)")
    return 0


def _cmd_worker(args: argparse.Namespace) -> int:
    from learning.worker import serve

    if not args.token:
        raise UsageError("a worker token is needed: --token or ROBOCOPILOT_WORKER_TOKEN")
    serve(args.server, args.token, args.name, args.workdir, args.poll, args.ranks)
    return 0
