"""Run episodes of a task with some controller and summarise them (success with a 95 %
interval, ordered subtask rates, episode length, simulated-time / wall-time factor)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from contract.intervals import wilson_interval
from control.tasks import make_task
from control.tasks.base import Split
from control.tasks.env import EnvConfig, TaskEnv


@dataclass(frozen=True)
class EpisodeResult:
    """How one episode went: one of the scripted expert's, or one the control process ran
    (`ControlSession.episode`), which also says who drove and what the copilot asked."""

    seed: int
    success: bool
    subtasks: tuple[bool, ...]
    steps: int  # recorded steps, at the policy rate
    sim_time: float
    wall_time: float
    info: dict[str, object] = field(default_factory=dict)
    human_steps: int = 0
    interventions: int = 0  # take-overs from the policy
    saved: str | None = None  # the recording's folder, when it was kept
    alerts: tuple[str, ...] = ()
    help_requests: int = 0  # times the copilot asked for help
    # take-overs that came within HELP_WINDOW s after a request: the requests that were right
    interventions_after_help: int = 0
    gave_up: bool = False  # the simulated operator ended it, stuck (OperatorConfig.give_up)


@dataclass(frozen=True)
class Summary:
    task: str
    split: str
    episodes: int
    success_rate: float
    success_ci95: tuple[float, float]
    subtask_rates: dict[str, float]
    mean_steps: float
    sim_wall_factor: float
    perturbed: bool

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def run_expert_episodes(task_name: str, episodes: int, seed: int = 0, split: Split = "train",
                        perturb: bool = False, config: EnvConfig | None = None,
                        on_episode: Callable[[EpisodeResult], None] | None = None
                        ) -> list[EpisodeResult]:
    """Episodes ``seed``, ``seed + 1``, … driven by the task's scripted expert. With
    ``perturb`` each episode gets one push at a random step of the task's perturb window."""
    env = TaskEnv(make_task(task_name), config)
    results = []
    for k in range(episodes):
        episode_seed = seed + k
        expert = env.task.expert(env.robot)
        obs = env.reset(episode_seed, split)
        rng = np.random.default_rng([episode_seed, 1])
        push_at = int(rng.integers(*env.task.perturb_window)) if perturb else -1
        pushed = None
        start = time.perf_counter()
        while True:
            if env.steps == push_at:
                pushed = env.perturb(rng)
            result = env.step(expert.act(obs))
            obs = result.observation
            if result.done:
                break
        info = dict(env.episode)
        if pushed is not None:
            info["perturbed"] = {"step": push_at, "body": pushed}
        episode = EpisodeResult(episode_seed, result.success, result.subtasks, env.steps,
                                env.sim.time, time.perf_counter() - start, info)
        results.append(episode)
        if on_episode is not None:
            on_episode(episode)
    env.sim.close()
    return results


def summarize(task_name: str, split: str, results: list[EpisodeResult],
              perturbed: bool = False) -> Summary:
    n = len(results)
    wins = sum(r.success for r in results)
    names = make_task(task_name).subtask_names
    rates = {name: (sum(r.subtasks[i] for r in results) / n if n else 0.0)
             for i, name in enumerate(names)}
    wall = sum(r.wall_time for r in results)
    return Summary(task_name, split, n, wins / n if n else 0.0, wilson_interval(wins, n), rates,
                   float(np.mean([r.steps for r in results])) if n else 0.0,
                   sum(r.sim_time for r in results) / wall if wall > 0 else 0.0, perturbed)
