"""Teaching a task with the simulated operator in the loop (paper, Algorithm 1).

Continual DAgger: K warm-up demonstrations → behaviour cloning → rounds of (rollouts of the
current policy in which the simulated operator takes over when it disagrees → aggregate →
fine-tune the current policy on everything collected). Baselines at the same numbers of
trajectories, as in the paper's tables: Batched DAgger trains from scratch on the aggregate
of each round; Offline BC trains from scratch on that many demonstrations alone.

Every stage leaves its result in the output directory (episode folders with a done mark,
checkpoints, evaluation JSON), so a teach run that was stopped picks up where it left off.
All policies are evaluated on the same held-back seeds, none of which was ever collected.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from control.operators.simulated import OperatorConfig
from control.tasks.base import Split
from control.tasks.evaluation import EpisodeResult, Summary
from learning.config import StepRule, TrainConfig, small_config
from learning.rollouts import RolloutSpec, exit_with_parent, run_episodes

Method = Literal["continual", "batched", "offline"]
DONE_MARK = ".collected"  # in a collection folder once all its episodes are written


@dataclass(frozen=True)
class TeachConfig:
    task: str = "pick"
    warmup: int = 10  # K: demonstrations before the first policy
    rounds: int = 2  # DAgger rounds after the warm-up
    episodes_per_round: int = 10  # M: rollouts collected per round
    # Rollouts per round, one entry per round, where rounds differ (the paper's budgets
    # 10, 15, 20, 30, 40: warm-up 10, then 5, 5, 10, 10); overrides rounds × M.
    round_sizes: tuple[int, ...] | None = None
    eval_episodes: int = 20
    eval_split: Split = "train"  # placements drawn like training's, on unseen seeds
    seed: int = 0
    train: TrainConfig = field(default_factory=small_config)
    finetune_steps: int | None = None  # gradient steps per round; default a third of train's
    finetune_lr: float | None = None  # learning rate of the rounds' fine-tuning; default train's
    baselines: bool = False  # also Batched DAgger and Offline BC
    workers: int = 2  # processes for collection and evaluation
    episode_seconds: float | None = None  # rollout time limit; default: the task's
    # > 1: rollouts record the policy's doubt (spread of this many sampled chunks), and the
    # copilot's help threshold is calibrated from the operator's take-overs at the end.
    doubt_samples: int = 1
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    # Steps of the from-scratch trainings (warm-up, Batched DAgger, Offline BC) and of the
    # rounds' fine-tuning by the size of their training sets; None: train's steps (and
    # finetune_steps) whatever the size.
    scratch_rule: StepRule | None = None
    finetune_rule: StepRule | None = None
    # Trainings at once: beyond 1, the baselines' trainings and evaluations (Batched
    # DAgger, Offline BC) run in processes of their own beside the Continual chain, each as
    # its turn would have made it (seeded); how fast a run goes, not what it gives.
    parallel: int = 1

    def sizes(self) -> list[int]:
        """Rollouts collected in each round."""
        if self.round_sizes is not None:
            return list(self.round_sizes)
        return [self.episodes_per_round] * self.rounds

    def seeds(self, stage: str, count: int) -> range:
        """Disjoint seed ranges per stage: no evaluated placement was ever trained on."""
        offsets = {"warmup": 0, "offline": 50_000, "eval": 90_000}
        base = self.seed * 100_000 + (offsets[stage] if stage in offsets
                                      else 1_000 * int(stage.removeprefix("round")))
        return range(base, base + count)

    def scratch_steps(self, windows: int) -> int:
        if self.scratch_rule is None:
            return self.train.steps
        return self.scratch_rule.steps(windows, self.train.batch_size)

    def finetune_steps_for(self, windows: int) -> int:
        if self.finetune_rule is not None:
            return self.finetune_rule.steps(windows, self.train.batch_size)
        return self.finetune_steps or max(1, self.train.steps // 3)

    def labelled(self, data: list[Collected]) -> int:
        """Windows of a training set that carry loss weight: the person's steps, and the
        policy's too where they are weighed."""
        if self.train.policy_step_weight > 0:
            return sum(d.steps for d in data)
        return sum(d.human_steps for d in data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Row:
    """One trained policy: the data it was trained on, and how it did on its own."""

    method: Method
    round: int  # 0: the warm-up policy
    trajectories: int  # episodes in its training set
    # Of the episodes collected in this round (with the previous policy; the warm-up's are
    # all demonstration): the share of steps the person drove, take-overs per episode, and
    # how often the task got done with the person's help.
    human_fraction: float
    interventions_per_episode: float | None
    collection_success: float
    human_steps_total: int  # steps the person drove over the whole training set
    transitions: int  # steps in the whole training set
    success: float
    success_ci95: tuple[float, float]
    subtasks: dict[str, float]
    checkpoint: str
    train_seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TeachResult:
    config: TeachConfig
    rows: list[Row]
    help: dict[str, Any] | None = None  # learning.doubt.Calibration over the DAgger rounds

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "rows": [r.to_dict() for r in self.rows],
                "help": self.help}


Progress = Callable[[str], None]  # one line of news per stage and episode


@dataclass(frozen=True)
class Collected:
    folder: Path
    episodes: list[EpisodeResult]

    @property
    def steps(self) -> int:
        return sum(e.steps for e in self.episodes)

    @property
    def human_steps(self) -> int:
        return sum(e.human_steps for e in self.episodes)


def _summaries_path(folder: Path) -> Path:
    return folder / DONE_MARK


def collect(spec: RolloutSpec, seeds: range, workers: int, say: Progress) -> Collected:
    """Episodes recorded into ``spec.out``; reused when an earlier run finished them."""
    assert spec.out is not None
    folder = spec.out
    mark = _summaries_path(folder)
    if mark.is_file():
        return Collected(folder, [EpisodeResult(**{**d, "subtasks": tuple(d["subtasks"]),
                                                    "alerts": tuple(d["alerts"])})
                                  for d in json.loads(mark.read_text())])
    if folder.exists():  # a collection cut short: its episodes would skew the round
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    done = 0

    def heard(e: EpisodeResult) -> None:
        nonlocal done
        done += 1
        say(f"  {folder.name} {done}/{len(seeds)}: seed {e.seed} "
            f"{'success' if e.success else 'failure'}, {e.human_steps}/{e.steps} steps by "
            f"the operator, {e.interventions} take-overs"
            f"{', gave up stuck' if e.gave_up else ''}")

    episodes = run_episodes(spec, seeds, workers, heard)
    mark.write_text(json.dumps([asdict(e) for e in episodes]))
    return Collected(folder, episodes)


def _train(folders: list[Path], config: TrainConfig, out: Path, init: Path | None,
           seed: int, say: Progress, bar: bool = True) -> tuple[Path, float]:
    from learning.checkpoint import load_checkpoint
    from learning.train import train

    if out.is_file():
        return out, float(load_checkpoint(out).training.get("seconds", 0.0))
    say(f"  training {out.name} on {len(folders)} folders"
        + (f", fine-tuning {init.name}" if init else ", from scratch")
        + f" ({config.steps} steps)")
    result = train(folders, config, out, init_checkpoint=init, seed=seed, progress_bar=bar)
    return result.checkpoint, result.seconds


@dataclass(frozen=True)
class _Job:
    """A from-scratch training and its evaluation, as teach's own turn would run them."""
    folders: tuple[Path, ...]
    train: TrainConfig
    out: Path
    teach: TeachConfig


def _train_and_evaluate(job: _Job) -> None:
    """In a process of its own (spawned). Terminated, it exits as from an exception, so
    that its evaluation's rollout processes are stopped with it; and it ends with the
    process that started it, however that ended."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    exit_with_parent()

    def say(line: str) -> None:
        print(f"  [beside] {line.strip()}", flush=True)

    checkpoint, _ = _train(list(job.folders), job.train, job.out, None, job.teach.seed, say,
                           bar=False)
    _evaluate(checkpoint, job.teach, say)


class _Beside:
    """Jobs run in processes beside the Continual chain, at most ``limit`` at once. They
    leave their checkpoints and evaluations where teach's own turns look for them, so
    the turns find them done; one that failed is simply done in its turn."""

    def __init__(self, limit: int, say: Progress) -> None:
        self.limit, self.say = limit, say
        self.waiting: list[_Job] = []
        self.running: list[tuple[_Job, Any]] = []

    def add(self, job: _Job) -> None:
        if not (job.out.is_file() and job.out.with_suffix(".eval.json").is_file()):
            self.waiting.append(job)
        self.poll()

    def poll(self) -> None:
        for job, proc in list(self.running):
            if not proc.is_alive():
                proc.join()
                self.running.remove((job, proc))
                if proc.exitcode:
                    self.say(f"  {job.out.name} beside the chain failed (exit "
                             f"{proc.exitcode}): it is trained in its turn")
        while self.waiting and len(self.running) < self.limit:
            job = self.waiting.pop(0)
            # Not a daemon: its evaluation starts rollout processes of its own.
            proc = mp.get_context("spawn").Process(target=_train_and_evaluate, args=(job,),
                                                   name=f"beside-{job.out.stem}")
            proc.start()
            self.running.append((job, proc))
            self.say(f"  {job.out.stem}: trained beside the chain")

    def drain(self, limit: int) -> None:
        """Waits for every job, now with ``limit`` at once (the chain is done)."""
        self.limit = max(self.limit, limit)
        while self.waiting or self.running:
            self.poll()
            time.sleep(0.5)

    def close(self) -> None:
        """Stops the jobs still running (teach failed or was stopped): their trainings'
        saved states stay, so the next invocation resumes them."""
        self.waiting.clear()
        for _, proc in self.running:
            if proc.is_alive():
                proc.terminate()
        for _, proc in self.running:
            proc.join()
        self.running.clear()


def _evaluate(checkpoint: Path, c: TeachConfig, say: Progress) -> Summary:
    from control.tasks.evaluation import Summary
    from learning.evaluate import evaluate

    cached = checkpoint.with_suffix(".eval.json")
    if cached.is_file():
        d = json.loads(cached.read_text())
        return Summary(**{**d, "success_ci95": tuple(d["success_ci95"])})
    seeds = c.seeds("eval", c.eval_episodes)
    done = 0

    def heard(e: EpisodeResult) -> None:
        nonlocal done
        done += 1
        say(f"  evaluating {checkpoint.name} {done}/{len(seeds)}: seed {e.seed} "
            f"{'success' if e.success else 'failure'}")

    summary = evaluate(checkpoint, c.task, c.eval_episodes, seeds.start, c.eval_split,
                       c.workers, on_episode=heard, episode_seconds=c.episode_seconds)
    cached.write_text(json.dumps(summary.to_dict()))
    return summary


def _row(method: Method, round_: int, data: list[Collected], new: Collected,
         checkpoint: Path, seconds: float, summary: Summary) -> Row:
    episodes = new.episodes
    demos = method == "offline" or round_ == 0
    return Row(method, round_, sum(len(d.episodes) for d in data),
               new.human_steps / max(1, new.steps),
               None if demos else sum(e.interventions for e in episodes) / len(episodes),
               sum(e.success for e in episodes) / len(episodes),
               sum(d.human_steps for d in data), sum(d.steps for d in data),
               summary.success_rate, summary.success_ci95, summary.subtask_rates,
               str(checkpoint), seconds)


def teach(c: TeachConfig, out: Path, say: Progress = print,
          on_row: Callable[[Row], None] | None = None) -> TeachResult:
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "teach-config.json"
    current = json.loads(json.dumps(c.to_dict()))
    if saved.is_file():
        if not same_settings(json.loads(saved.read_text()), current, TeachConfig().to_dict()):
            raise ValueError(f"{out} holds a teach run with another configuration; choose "
                             "another --out or delete it")
    else:
        saved.write_text(json.dumps(current, indent=1))
    rows: list[Row] = []

    def add(row: Row) -> None:
        rows.append(row)
        if on_row is not None:
            on_row(row)

    def demos(folder: str, seeds: range) -> Collected:
        say(f"{folder}: {len(seeds)} demonstrations by the operator")
        # A camera policy's demonstrations are recorded with its wrist frames.
        return collect(RolloutSpec(c.task, None, "train", "simulated", out / folder,
                                   c.operator, episode_seconds=c.episode_seconds,
                                   image_size=c.train.policy.image_size, round_id=folder),
                       seeds, c.workers, say)

    def scratch(data: list[Collected]) -> TrainConfig:
        return replace(c.train, steps=c.scratch_steps(c.labelled(data)))

    def finetune(data: list[Collected]) -> TrainConfig:
        return replace(c.train, steps=c.finetune_steps_for(c.labelled(data)),
                       lr=c.finetune_lr or c.train.lr)

    warm = demos("round-00", c.seeds("warmup", c.warmup))
    data = [warm]
    sizes = c.sizes()
    beside = _Beside(c.parallel - 1 if c.baselines and sizes else 0, say)
    try:
        if beside.limit:
            # Offline BC's demonstrations first, so that its trainings can go on beside the
            # chain from the start (the last, largest, first: the longest to wait for).
            extra = demos("offline", c.seeds("offline", sum(sizes)))
            by_seed = sorted(extra.episodes, key=lambda e: e.seed)
            for r in range(len(sizes), 0, -1):
                take = sum(sizes[:r])
                _subset(extra.folder, out / f"offline-{r:02d}", take)
                part = Collected(out / f"offline-{r:02d}", by_seed[:take])
                beside.add(_Job((warm.folder, part.folder), scratch([warm, part]),
                                out / f"offline-{r:02d}.pt", c))
        policy, seconds = _train([warm.folder], scratch(data), out / "continual-00.pt", None,
                                 c.seed, say)
        add(_row("continual", 0, data, warm, policy, seconds, _evaluate(policy, c, say)))
        for r, size in enumerate(sizes, start=1):
            name = f"round-{r:02d}"
            say(f"{name}: {size} rollouts of {policy.name} with the operator watching")
            new = collect(RolloutSpec(c.task, policy, "train", "simulated", out / name, c.operator,
                                      episode_seconds=c.episode_seconds,
                                      image_size=c.train.policy.image_size, round_id=name,
                                      doubt_samples=c.doubt_samples),
                          c.seeds(f"round{r}", size), c.workers, say)
            data.append(new)
            if beside.limit:  # Batched DAgger on this round's aggregate, beside the chain
                beside.add(_Job(tuple(d.folder for d in data), scratch(data),
                                out / f"batched-{r:02d}.pt", c))
            policy, seconds = _train([d.folder for d in data], finetune(data),
                                     out / f"continual-{r:02d}.pt", policy, c.seed, say)
            add(_row("continual", r, data, new, policy, seconds, _evaluate(policy, c, say)))
            beside.poll()
        beside.drain(c.parallel)  # the turns below find these done
    finally:
        beside.close()  # nothing left running if the chain failed or was stopped

    if c.baselines and sizes:
        # Batched DAgger: from scratch on each round's aggregate.
        for r in range(1, len(sizes) + 1):
            batched, seconds = _train([d.folder for d in data[:r + 1]], scratch(data[:r + 1]),
                                      out / f"batched-{r:02d}.pt", None, c.seed, say)
            everything = Collected(out, [e for d in data[:r + 1] for e in d.episodes])
            add(_row("batched", r, data[:r + 1], everything, batched, seconds,
                     _evaluate(batched, c, say)))
        # Offline BC at each round's trajectory count: the warm-up plus more demonstrations.
        extra = demos("offline", c.seeds("offline", sum(sizes)))
        by_seed = sorted(extra.episodes, key=lambda e: e.seed)  # as _subset picks them
        for r in range(1, len(sizes) + 1):
            take = sum(sizes[:r])
            folder = out / f"offline-{r:02d}"
            _subset(extra.folder, folder, take)
            part = Collected(folder, by_seed[:take])
            offline, seconds = _train([warm.folder, folder], scratch([warm, part]),
                                      out / f"offline-{r:02d}.pt", None, c.seed, say)
            add(_row("offline", r, [warm, part], part, offline, seconds,
                     _evaluate(offline, c, say)))
    result = TeachResult(c, rows, _calibrate_help(c, data[1:], say))
    (out / "teach.json").write_text(json.dumps(result.to_dict(), indent=1))
    return result


# Training settings whose default is not what runs stored before the setting existed
# did: before blend steps were labelled as such (blend_rule), training counted them as
# the person's steps.
TRAIN_BEFORE_THEY_EXISTED: dict[str, Any] = {"blend_rule": "human"}


def same_settings(stored: dict[str, Any], current: dict[str, Any],
                  defaults: dict[str, Any]) -> bool:
    """Whether a run begun with the ``stored`` settings goes on with the ``current`` ones.
    Settings added since it began count as what the code did before they existed (their
    ``defaults``, unless ``TRAIN_BEFORE_THEY_EXISTED`` says otherwise), so an older run still
    resumes; the worker and parallel counts are not compared, as they only change how
    fast a run goes (each episode and training is seeded on its own); any other setting
    that differs is another run."""
    def comparable(settings: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in settings.items() if k not in ("workers", "parallel")}

    plain = json.loads(json.dumps(defaults))  # tuples as the stored JSON has them: lists
    if isinstance(plain.get("train"), dict):
        plain["train"] = {**plain["train"], **TRAIN_BEFORE_THEY_EXISTED}
    return comparable(_with_defaults(stored, plain)) == comparable(json.loads(json.dumps(current)))


def _with_defaults(stored: Any, defaults: Any) -> Any:
    """``stored`` with the keys it lacks taken from ``defaults``, recursively."""
    if not isinstance(stored, dict) or not isinstance(defaults, dict):
        return stored
    return {**defaults, **{k: _with_defaults(v, defaults.get(k)) for k, v in stored.items()}}


def _calibrate_help(c: TeachConfig, rounds: list[Collected], say: Progress
                    ) -> dict[str, Any] | None:
    """How well the policy's doubt foretold the operator's take-overs in the rounds."""
    from learning.doubt import calibrate

    if c.doubt_samples < 2 or not rounds:
        return None
    try:
        cal = calibrate([r.folder for r in rounds])
    except ValueError as e:  # no take-over at all: nothing to calibrate from
        say(f"help threshold: {e}")
        return None
    say(f"help threshold {cal.threshold:.4f} rad: a request preceded {cal.recall:.0%} of "
        f"{cal.takeovers} take-overs; false alarms on {cal.false_alarm_rate:.1%} of "
        f"{cal.policy_steps} policy steps")
    return cal.to_dict()


def _subset(source: Path, dest: Path, count: int) -> None:
    """The first ``count`` demonstrations (by seed) of ``source`` as links under ``dest``."""
    from contract.episode import META_FILE, read_meta

    episodes = sorted((p for p in source.iterdir() if (p / META_FILE).is_file()),
                      key=lambda p: read_meta(p).seed or 0)
    dest.mkdir(exist_ok=True)
    for path in episodes[:count]:
        link = dest / path.name
        if not link.exists():
            link.symlink_to(path.resolve(), target_is_directory=True)
