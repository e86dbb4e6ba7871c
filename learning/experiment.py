"""The paper's simulation experiment: Offline BC, Continual DAgger and Batched DAgger at
the same trajectory budgets (10 warm-up demonstrations, then 15, 20, 30, 40), over several
seeds, every policy evaluated on held-out placements.

One `teach` run per seed does all the work (warm-up, rounds sized to reach each budget,
both baselines at every budget) in its own folder, so a stopped experiment resumes where it
was. A finished seed's rows are put on record in the results folder, which is small and can
be kept apart from the bulky episodes and checkpoints: a seed on record is not run again,
even on another machine. This module only plans those runs and reduces their rows to
mean ± standard error.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from itertools import pairwise
from pathlib import Path
from typing import Any

from learning.config import StepRule, TrainConfig, small_config
from learning.dagger import (
    Method,
    Progress,
    Row,
    TeachConfig,
    TeachResult,
    same_settings,
    teach,
)

PAPER_BUDGETS = (10, 15, 20, 30, 40)


# The table's recipe was frozen (docs/experiments/pick/experiment-config.json) before blend
# steps had a label of their own: they were trained on as the person's. A stored recipe
# without the setting compares as this, so its seeds go on as they began.
TABLE_BLEND_RULE = "human"


@dataclass(frozen=True)
class ExperimentConfig:
    task: str
    seeds: int = 3
    budgets: tuple[int, ...] = PAPER_BUDGETS  # trajectories; the first is the warm-up
    eval_episodes: int = 50  # per policy, on held-out ("test") placements
    train: TrainConfig = field(default_factory=lambda: small_config(blend_rule=TABLE_BLEND_RULE))
    finetune_steps: int | None = None
    workers: int = 2
    episode_seconds: float | None = None
    scratch_rule: StepRule | None = None  # see TeachConfig
    finetune_rule: StepRule | None = None
    parallel: int = 1  # trainings at once (TeachConfig.parallel)

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ValueError("seeds must be at least 1")
        if len(self.budgets) < 2 or any(b <= a for a, b in pairwise(self.budgets)):
            raise ValueError(f"budgets must rise, warm-up first: {self.budgets}")
        if self.budgets[0] < 1:
            raise ValueError("the warm-up budget must be at least 1")

    def teach_config(self, seed: int) -> TeachConfig:
        b = self.budgets
        return TeachConfig(task=self.task, warmup=b[0], rounds=len(b) - 1,
                           round_sizes=tuple(y - x for x, y in pairwise(b)),
                           eval_episodes=self.eval_episodes, eval_split="test", seed=seed,
                           train=self.train, finetune_steps=self.finetune_steps,
                           baselines=True, workers=self.workers,
                           episode_seconds=self.episode_seconds,
                           scratch_rule=self.scratch_rule, finetune_rule=self.finetune_rule,
                           parallel=self.parallel)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Cell:
    """One method at one budget, over the seeds."""

    method: Method
    trajectories: int
    seeds: int
    success_mean: float
    success_stderr: float  # of the mean over seeds (0 with one seed)
    human_fraction: float  # of the steps in the training set, mean over seeds
    transitions: float  # steps in the training set, mean over seeds
    subtasks: dict[str, float]  # success per subtask, mean over seeds

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _stderr(values: list[float]) -> float:
    if len(values) < 2:
        return 0.0
    mean = sum(values) / len(values)
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return math.sqrt(var / len(values))


def _at_budgets(result: TeachResult) -> dict[tuple[Method, int], Row]:
    """Each method's row per budget. At the warm-up budget all three are one policy (the
    warm-up's), so it stands for each of them there."""
    rows: dict[tuple[Method, int], Row] = {}
    for row in result.rows:
        rows[(row.method, row.trajectories)] = row
        if row.round == 0:
            for method in ("batched", "offline"):
                rows[(method, row.trajectories)] = replace(row, method=method)
    return rows


def aggregate(results: list[TeachResult]) -> list[Cell]:
    """Mean ± standard error over the seeds, per method and budget."""
    per_seed = [_at_budgets(r) for r in results]
    keys = sorted({k for rows in per_seed for k in rows},
                  key=lambda k: (("offline", "continual", "batched").index(k[0]), k[1]))
    cells = []
    for method, budget in keys:
        rows = [rows[(method, budget)] for rows in per_seed if (method, budget) in rows]
        success = [r.success for r in rows]
        subtasks = sorted({name for r in rows for name in r.subtasks})
        cells.append(Cell(
            method, budget, len(rows), sum(success) / len(rows), _stderr(success),
            sum(r.human_steps_total / max(1, r.transitions) for r in rows) / len(rows),
            sum(r.transitions for r in rows) / len(rows),
            {name: sum(r.subtasks.get(name, 0.0) for r in rows) / len(rows)
             for name in subtasks}))
    return cells


@dataclass
class ExperimentResult:
    config: ExperimentConfig
    cells: list[Cell]
    runs: list[TeachResult]
    # This invocation's wall time only: a resumed experiment's seeds each keep their own
    # total in ``seeds``, and the whole experiment's is the report's ``wall_seconds_total``.
    wall_seconds: float
    machines: list[str] = field(default_factory=list)  # where the seeds ran, each once
    # Per seed on record: its number, the machine it ran on, its wall time (s).
    seeds: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "invocation_wall_seconds": self.wall_seconds,
                "machines": self.machines, "seeds": self.seeds,
                "cells": [c.to_dict() for c in self.cells],
                "runs": [r.to_dict() for r in self.runs]}


class WallClock:
    """Wall time over every invocation that worked on an experiment: it resumes, and one
    stopped part-way (a session's end, a reboot) counts up to its last progress line,
    which ``save`` is called on."""

    def __init__(self, out: Path, clock: Callable[[], float] = time.monotonic) -> None:
        self.path = out / "wall-seconds.json"
        self.before = (float(json.loads(self.path.read_text())["seconds"])
                       if self.path.is_file() else 0.0)
        self.clock = clock
        self.start = clock()
        out.mkdir(parents=True, exist_ok=True)

    def this_invocation(self) -> float:
        return self.clock() - self.start

    def save(self) -> float:
        total = self.before + self.this_invocation()
        partial = self.path.with_suffix(".json.partial")
        partial.write_text(json.dumps({"seconds": total}))
        partial.replace(self.path)  # a kill mid-write leaves the last whole count
        return total


def machine() -> str:
    """The host in a line: a seed's figures (its wall time above all) depend on it."""
    import torch

    gpu = (torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU")
    return f"{platform.machine()}, {os.cpu_count()} CPUs, {gpu}, torch {torch.__version__}"


def _check_config(folder: Path, c: ExperimentConfig) -> None:
    saved = folder / "experiment-config.json"
    current = json.loads(json.dumps(c.to_dict()))
    if saved.is_file():
        if not same_settings(json.loads(saved.read_text()), current,
                             ExperimentConfig(task=c.task).to_dict()):
            raise ValueError(f"{folder} holds an experiment with another configuration; "
                             "choose another folder or delete it")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        saved.write_text(json.dumps(current, indent=1))


def _put_on_record(path: Path, result: TeachResult, work: Path, wall_seconds: float) -> None:
    """A finished seed's rows, its checkpoints named relative to the work folder (the
    record is meant to be kept and moved; the work folder's place is the machine's), the
    machine it ran on and its wall time."""
    rows = [{**r.to_dict(), "checkpoint": os.path.relpath(r.checkpoint, work)}
            for r in result.rows]
    from contract.episode import atomic_write

    atomic_write(path, json.dumps({**result.to_dict(), "rows": rows, "machine": machine(),
                                   "wall_seconds": wall_seconds}, indent=1).encode())


def _on_record(path: Path, expected: TeachConfig) -> tuple[TeachResult, dict[str, Any]]:
    try:
        d = json.loads(path.read_text())
        same = same_settings(d["config"], expected.to_dict(), TeachConfig().to_dict())
        rows = [Row(**{**r, "success_ci95": tuple(r["success_ci95"])}) for r in d["rows"]]
        result = TeachResult(expected, rows, d["help"])
        # Records from before seeds kept their wall time have none.
        seen = {"seed": expected.seed, "machine": str(d["machine"]),
                "wall_seconds": d.get("wall_seconds")}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a seed's record ({e}); delete it to run the seed "
                         "again") from None
    if not same:
        raise ValueError(f"{path} records a seed run with another configuration; delete "
                         "it to run the seed again")
    return result, seen


def run(c: ExperimentConfig, out: Path, say: Progress = print,
        on_seed: Callable[[int, TeachResult, dict[str, Any]], None] | None = None,
        work: Path | None = None) -> ExperimentResult:
    """Every seed's teach run, then the reduction. Each seed runs under ``work`` (default
    ``out``), resuming what an earlier invocation left there, and is put on record in
    ``out`` as ``seed-N.json`` when it finishes; a seed on record is not run again."""
    work = work or out
    for folder in dict.fromkeys((out, work)):
        _check_config(folder, c)
    start = time.monotonic()
    runs: list[TeachResult] = []
    machines: list[str] = []
    records: list[dict[str, Any]] = []
    for seed in range(c.seeds):
        def tagged(line: str, seed: int = seed) -> None:
            say(f"[seed {seed + 1}/{c.seeds}] {line}")

        record = out / f"seed-{seed}.json"
        if record.is_file():
            tagged(f"on record in {record}: not run again")
        else:
            folder = work / f"seed-{seed}"
            clock = WallClock(folder)  # this seed's own, over every invocation it took

            def timed(line: str, tagged: Progress = tagged, clock: WallClock = clock) -> None:
                tagged(line)
                clock.save()

            result = teach(c.teach_config(seed), folder, say=timed)
            _put_on_record(record, result, work, clock.save())
        result, seen = _on_record(record, c.teach_config(seed))
        runs.append(result)
        records.append(seen)
        machines += [seen["machine"]] if seen["machine"] not in machines else []
        if on_seed is not None:
            on_seed(seed, result, seen)
    return ExperimentResult(c, aggregate(runs), runs, time.monotonic() - start, machines,
                            records)
