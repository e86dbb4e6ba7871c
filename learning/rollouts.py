"""Episodes of the control process on the simulation backend, spread over processes.

The same path the robot runs (`control.run.ControlSession`: the control core at the joint rate,
the bilateral controller, the policy runner replanning every action horizon), so what is
measured here is what the operator would see: the policy alone for evaluation, or the
simulated operator watching it, taking over and recording for DAgger's data collection.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from control.run import EpisodeSummary
from control.sim_operator import OperatorConfig
from control.tasks.base import Split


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


class _Worker:
    """One process's control session, built once and reused for its episodes."""

    def __init__(self, spec: RolloutSpec, threads: int | None) -> None:
        import control  # noqa: F401  (offscreen GL backend before MuJoCo loads)
        from control.run import ControlSession, SimRunConfig

        self.policy = policy = None
        image_size = spec.image_size
        if spec.policy is not None:
            import torch

            from learning.policy_adapter import load_policy

            if threads is not None:
                torch.set_num_threads(threads)
            self.policy = policy = load_policy(spec.policy, spec.num_inference_steps,
                                               device="cpu", doubt_samples=spec.doubt_samples)
            image_size = image_size or policy.config.image_size
        if policy is None and spec.operator != "simulated":
            raise ValueError("episodes without a policy need the simulated operator")
        self.session = ControlSession(SimRunConfig(
            task=spec.task, split=spec.split, operator=spec.operator,
            operator_config=spec.operator_config, image_size=image_size,
            episode_seconds=spec.episode_seconds), policy)
        if spec.out is not None:
            self.session.record_to(spec.out, session_id=spec.session_id,
                                   round_id=spec.round_id,
                                   operator="simulated" if spec.operator == "simulated"
                                   else "policy")

    def episode(self, seed: int) -> EpisodeSummary:
        # Whichever process runs it and whatever ran before, an episode is its seed's.
        if self.policy is not None:
            self.policy.reseed(seed)
        return self.session.episode(seed)


_worker: _Worker | None = None


def _init(spec: RolloutSpec, threads: int) -> None:
    global _worker
    _worker = _Worker(spec, threads)


def _episode(seed: int) -> EpisodeSummary:
    assert _worker is not None
    return _worker.episode(seed)


def run_episodes(spec: RolloutSpec, seeds: Sequence[int], workers: int = 2,
                 on_episode: Callable[[EpisodeSummary], None] | None = None
                 ) -> list[EpisodeSummary]:
    """One episode per seed, sorted by seed; ``on_episode`` hears each as it finishes."""
    seeds = list(seeds)
    workers = max(1, min(workers, len(seeds)))
    results = []
    if workers == 1:
        worker = _Worker(spec, None)
        try:
            for seed in seeds:
                results.append(worker.episode(seed))
                if on_episode is not None:
                    on_episode(results[-1])
        finally:
            worker.session.close()
    else:
        # spawn: a fresh interpreter per process (MuJoCo/EGL and torch threads do not fork);
        # one torch thread each, so the processes share the cores instead of fighting.
        with multiprocessing.get_context("spawn").Pool(workers, _init, (spec, 1)) as pool:
            for summary in pool.imap_unordered(_episode, seeds):
                results.append(summary)
                if on_episode is not None:
                    on_episode(summary)
    return sorted(results, key=lambda r: r.seed)
