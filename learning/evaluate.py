"""A checkpoint evaluated in simulation: seeded episodes of the policy alone, driven through
the control process as on the robot (`learning.rollouts`), side by side in a few processes,
summarised with a 95 % interval and per-subtask rates (control.tasks.evaluation)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from control.tasks.base import Split
from control.tasks.evaluation import EpisodeResult, Summary, summarize
from learning.rollouts import RolloutSpec, run_episodes


def evaluate(policy_path: Path, task: str, episodes: int, seed: int = 0, split: Split = "test",
             workers: int = 2, num_inference_steps: int | None = None,
             on_episode: Callable[[EpisodeResult], None] | None = None,
             episode_seconds: float | None = None, side_by_side: int | None = None
             ) -> Summary:
    """Episodes ``seed`` … ``seed + episodes - 1`` with nobody at the leader, up to
    ``side_by_side`` at a time in each process (default: all of its share) sharing one
    forward pass of the policy (`learning.rollouts.run_episodes`)."""
    spec = RolloutSpec(task, Path(policy_path), split, "none",
                       num_inference_steps=num_inference_steps,
                       episode_seconds=episode_seconds)
    # A take-over with nobody at the leader (a grab detected from contact forces) hands
    # the robot to no one: the episode counts as the failure it then is.
    results = run_episodes(spec, range(seed, seed + episodes), workers, on_episode,
                           side_by_side)
    return summarize(task, split, results)
