"""A checkpoint evaluated in simulation: seeded episodes in parallel processes, summarised
with a 95 % interval and per-subtask rates (control.tasks.evaluation)."""

from __future__ import annotations

import multiprocessing
import time
from collections import deque
from pathlib import Path

from control.tasks.base import Observation, Split
from control.tasks.evaluation import EpisodeResult, Summary, summarize


def rollout(policy_path: Path, task: str, seeds: list[int], split: Split,
            num_inference_steps: int | None = None) -> list[EpisodeResult]:
    """Episodes driven by the policy alone: a chunk every `action_horizon` steps from the
    newest observations (as the control process's runner replans)."""
    import control  # noqa: F401  (offscreen GL backend before MuJoCo loads)
    from control.tasks import make_task
    from control.tasks.env import EnvConfig, TaskEnv
    from learning.policy_adapter import load_policy

    policy = load_policy(policy_path, num_inference_steps, device="cpu")
    config = policy.config
    env = TaskEnv(make_task(task), EnvConfig(image_size=config.image_size))
    results = []
    for seed in seeds:
        history: deque[Observation] = deque(maxlen=policy.obs_horizon)
        history.append(env.reset(seed, split))
        start = time.perf_counter()
        while True:
            chunk = policy.infer(list(history))
            for action in chunk[:config.action_horizon]:
                result = env.step(action)
                history.append(result.observation)
                if result.done:
                    break
            if result.done:
                break
        results.append(EpisodeResult(seed, result.success, result.subtasks, env.steps,
                                     env.sim.time, time.perf_counter() - start,
                                     dict(env.episode)))
    env.sim.close()
    return results


def evaluate(policy_path: Path, task: str, episodes: int, seed: int = 0, split: Split = "test",
             workers: int = 2, num_inference_steps: int | None = None) -> Summary:
    seeds = list(range(seed, seed + episodes))
    workers = max(1, min(workers, episodes))
    shares = [seeds[k::workers] for k in range(workers)]
    if workers == 1:
        results = rollout(policy_path, task, seeds, split, num_inference_steps)
    else:
        # spawn: a fresh interpreter per process (MuJoCo/EGL and torch threads do not fork).
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            parts = pool.starmap(rollout, [(policy_path, task, share, split,
                                            num_inference_steps) for share in shares])
        results = sorted((r for part in parts for r in part), key=lambda r: r.seed)
    return summarize(task, split, results)
