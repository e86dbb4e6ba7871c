"""Episodes of the control process on the simulation backend, spread over processes, a
policy's episodes stepped side by side in each with one forward pass for all of them
(`learning.inference_batch`).

The same path the robot runs (`control.session.ControlSession`: the control core at the joint rate,
the bilateral controller, the policy runner replanning every action horizon), so what is
measured here is what the operator would see: the policy alone for evaluation, or the
simulated operator watching it, taking over and recording for DAgger's data collection.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import multiprocessing.queues
import os
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from queue import Empty
from typing import TYPE_CHECKING, Literal

from control.operators.simulated import OperatorConfig
from control.policy.runner import Policy
from control.process import ControlProcessConfig, build_control_process
from control.session import ControlSession
from control.tasks.base import Split
from control.tasks.evaluation import EpisodeResult

if TYPE_CHECKING:
    from learning.inference_batch import BatchedPolicy, InferenceBatcher
    from learning.policy_adapter import DiffusionPolicy


@dataclass(frozen=True)
class RolloutSpec:
    task: str
    policy: Path | None  # a checkpoint; None: the operator demonstrates every step
    split: Split = "train"
    operator: Literal["simulated", "none"] = "none"
    out: Path | None = None  # record every episode under this directory
    operator_config: OperatorConfig = field(default_factory=OperatorConfig)
    num_inference_steps: int | None = None  # DDIM steps; default: the checkpoint's
    image_size: tuple[int, int] | None = None  # wrist frames; default: the policy's
    episode_seconds: float | None = None  # default: the task's step limit
    doubt_samples: int = 1  # > 1: the policy reports its doubt (recorded per step)
    session_id: str = "local"
    round_id: str | None = None
    # How one chunk follows another. The tables in docs/experiments.md were all measured
    # with "async", the control process's default before real-time chunking became it:
    # teach and experiment keep it, so that their seeds stay alike.
    chunking: Literal["async", "sync", "rtc"] = "async"


def _session(spec: RolloutSpec, policy: Policy | None, image_size: tuple[int, int] | None
             ) -> ControlSession:
    if policy is None and spec.operator != "simulated":
        raise ValueError("episodes without a policy need the simulated operator")
    config = ControlProcessConfig(task=spec.task, split=spec.split, operator=spec.operator,
                                  cameras=image_size, out=spec.out, chunking=spec.chunking)
    return build_control_process(config, policy=policy, operator=spec.operator_config,
                                 episode_seconds=spec.episode_seconds,
                                 session_id=spec.session_id, round_id=spec.round_id).session


class _Worker:
    """One process's episodes: one control session per episode that runs at a time, all
    sharing one policy whose chunks for every waiting episode come from one forward pass
    (`learning.inference_batch`). Sessions are built once and reused."""

    def __init__(self, spec: RolloutSpec, threads: int | None) -> None:
        import control  # noqa: F401  (offscreen GL backend before MuJoCo loads)

        self.spec = spec
        self.policy: DiffusionPolicy | None = None
        self.image_size = spec.image_size
        if spec.policy is not None:
            import torch

            from learning.policy_adapter import load_policy

            if threads is not None:
                torch.set_num_threads(threads)
            self.policy = load_policy(spec.policy, spec.num_inference_steps, device="cpu",
                                      doubt_samples=spec.doubt_samples)
            self.image_size = self.image_size or self.policy.config.image_size
        self.sessions: list[tuple[ControlSession, BatchedPolicy | None]] = []
        self.batcher: InferenceBatcher | None = None

    def episodes(self, seeds: Sequence[int], on_episode: Callable[[EpisodeResult], None],
                 side_by_side: int | None = None) -> None:
        """Every seed's episode, up to ``side_by_side`` at a time (default: all), each
        reported to ``on_episode`` as it ends."""
        seeds = list(seeds)
        width = max(1, min(side_by_side or len(seeds), len(seeds)))
        if self.batcher is None and self.policy is not None:
            from learning.inference_batch import InferenceBatcher

            self.batcher = InferenceBatcher(self.policy)
        if self.batcher is None:
            width = 1  # nothing to batch: the operator's demonstrations run one by one
        while len(self.sessions) < width:
            client = self.batcher.client() if self.batcher is not None else None
            self.sessions.append((_session(self.spec, client, self.image_size), client))
        todo = iter(seeds)

        def job(session: ControlSession, client: BatchedPolicy | None) -> None:
            for seed in todo:  # shared: each job takes the next seed when it is free
                # Whichever session runs it and whatever ran before, an episode is its
                # seed's.
                if client is not None:
                    client.reseed(seed)
                on_episode(session.episode(seed))

        if self.batcher is None:
            job(*self.sessions[0])
        else:
            self.batcher.run([lambda pair=pair: job(*pair) for pair in self.sessions[:width]])

    def close(self) -> None:
        for session, _ in self.sessions:
            session.close()


def exit_with_parent() -> None:
    """Ends this process when the one that started it ends, however it ended. A parent
    killed outright (SIGKILL, or SIGTERM to a script without the CLI's handler) runs no
    cleanup, and its workers went on recording episodes into a folder that the next run
    collects again: their half-written episodes vanished under them, and a finished one
    could double a seed."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _process(spec: RolloutSpec, seeds: list[int], side_by_side: int | None,
             results: multiprocessing.queues.Queue[tuple[str, object]]) -> None:
    """A worker process: its share of the seeds, each summary sent back as it ends."""
    exit_with_parent()
    try:
        worker = _Worker(spec, 1)
        try:
            worker.episodes(seeds, lambda s: results.put(("episode", s)), side_by_side)
        finally:
            worker.close()
    except BaseException:
        results.put(("error", traceback.format_exc()))
        raise


def run_episodes(spec: RolloutSpec, seeds: Sequence[int], workers: int = 2,
                 on_episode: Callable[[EpisodeResult], None] | None = None,
                 side_by_side: int | None = None) -> list[EpisodeResult]:
    """One episode per seed, sorted by seed; ``on_episode`` hears each as it finishes.

    The seeds are shared out over ``workers`` processes; in each, a policy's episodes run
    ``side_by_side`` at a time (default: all of the process's share) with one forward pass
    for all of them."""
    seeds = list(seeds)
    workers = max(1, min(workers, len(seeds)))
    results: list[EpisodeResult] = []

    def heard(summary: EpisodeResult) -> None:
        results.append(summary)
        if on_episode is not None:
            on_episode(summary)

    if workers == 1:
        worker = _Worker(spec, None)
        try:
            worker.episodes(seeds, heard, side_by_side)
        finally:
            worker.close()
        return sorted(results, key=lambda r: r.seed)
    # spawn: a fresh interpreter per process (MuJoCo/EGL and torch threads do not fork);
    # one torch thread each, so the processes share the cores instead of fighting.
    ctx = multiprocessing.get_context("spawn")
    queue: multiprocessing.queues.Queue[tuple[str, object]] = ctx.Queue()
    # Every worker-th seed: the shares mix early and late seeds alike.
    procs = [ctx.Process(target=_process, args=(spec, seeds[k::workers], side_by_side, queue),
                         name=f"rollouts-{k}", daemon=True) for k in range(workers)]
    for p in procs:
        p.start()
    try:
        while len(results) < len(seeds):
            try:
                kind, payload = queue.get(timeout=1.0)
            except Empty:
                if any(p.exitcode not in (None, 0) for p in procs):
                    raise RuntimeError("a rollout process died: "
                                       + ", ".join(f"{p.name} exit {p.exitcode}"
                                                   for p in procs)) from None
                continue
            if kind == "error":
                raise RuntimeError(f"a rollout process failed:\n{payload}")
            assert isinstance(payload, EpisodeResult)
            heard(payload)
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join()
    return sorted(results, key=lambda r: r.seed)
