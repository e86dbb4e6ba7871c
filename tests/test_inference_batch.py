"""Episodes stepped side by side with one forward pass for all of them
(`learning.inference_batch`): the batcher's rules on a stand-in policy, the network's
per-episode noise, and whole rollouts recorded both ways on the real control process."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_learning_helpers import record_demos, tiny

from contract.episode import load_episode, read_meta
from control.tasks.base import Observation
from learning.config import PolicyConfig
from learning.dataset import find_episode_dirs
from learning.diffusion import DiffusionPolicyModel
from learning.evaluate import evaluate
from learning.inference_batch import InferenceBatcher
from learning.rollouts import RolloutSpec, run_episodes
from learning.train import train


class Counting:
    """A stand-in policy: each chunk holds the history's newest time and a draw of the
    request's own generator; every pass is logged with its size."""

    obs_horizon = 1
    action_horizon = 2
    action_dt = 0.1
    device = "cpu"

    def __init__(self, refuse: float | None = None) -> None:
        self.passes: list[int] = []
        self.refuse = refuse  # an observation time the "network" cannot take

    def infer_many(self, requests: Sequence[tuple[Sequence[Observation], torch.Generator]]
                   ) -> list[tuple[np.ndarray, float | None]]:
        self.passes.append(len(requests))
        out = []
        for history, gen in requests:
            t = history[-1].time
            if t == self.refuse:
                raise ValueError(f"cannot take t={t}")
            out.append((np.array([[t, float(torch.rand(1, generator=gen))]]), None))
        return out


def _obs(t: float) -> Observation:
    return Observation(t, np.zeros(2), np.zeros(2), np.zeros(3), np.zeros(3), {})


def test_episodes_waiting_together_share_one_pass_and_the_ones_that_end_are_not_waited_for(
        ) -> None:
    policy = Counting()
    batcher = InferenceBatcher(policy)
    got: dict[str, list[float]] = {"a": [], "b": [], "c": []}

    def episode(name: str, chunks: int) -> None:
        client = batcher.client()
        client.reseed(7)
        for k in range(chunks):
            got[name].append(float(client.infer([_obs(float(k))])[0, 0]))

    batcher.run([lambda: episode("a", 3), lambda: episode("b", 1), lambda: episode("c", 2)])
    # Three wait at first; b ends, then two; c ends, then a alone.
    assert policy.passes == [3, 2, 1]
    assert got == {"a": [0.0, 1.0, 2.0], "b": [0.0], "c": [0.0, 1.0]}
    assert (batcher.passes, batcher.requests) == (3, 6)


def test_each_episode_draws_from_its_own_generator_whatever_it_is_batched_with() -> None:
    policy = Counting()
    batcher = InferenceBatcher(policy)
    draws: dict[int, list[float]] = {}

    def episode(seed: int) -> None:
        client = batcher.client()
        client.reseed(seed)
        draws[seed] = [float(client.infer([_obs(0.0)])[0, 1]) for _ in range(2)]

    batcher.run([lambda s=s: episode(s) for s in (1, 2, 1)])
    alone = batcher.client()
    alone.reseed(1)
    assert draws[1] == [float(alone.infer([_obs(0.0)])[0, 1]) for _ in range(2)]
    assert draws[1] != draws[2]


def test_a_request_the_policy_refuses_fails_alone_and_a_failing_episode_stops_nobody(
        ) -> None:
    policy = Counting(refuse=1.0)
    batcher = InferenceBatcher(policy)
    seen: list[str] = []

    def refused() -> None:
        client = batcher.client()
        with pytest.raises(ValueError, match="cannot take"):
            client.infer([_obs(1.0)])
        seen.append("refused, went on")
        client.infer([_obs(2.0)])

    def fine() -> None:
        client = batcher.client()
        client.infer([_obs(0.0)])
        client.infer([_obs(0.0)])
        seen.append("fine")

    def crashing() -> None:
        batcher.client().infer([_obs(0.0)])
        raise RuntimeError("episode crashed")

    with pytest.raises(RuntimeError, match="episode crashed"):
        batcher.run([refused, fine, crashing])
    assert sorted(seen) == ["fine", "refused, went on"]
    # The pass with the refused request was answered one request at a time.
    assert policy.passes[:4] == [3, 1, 1, 1]


def test_a_batcher_runs_one_set_of_jobs_at_a_time_and_answers_directly_outside_one() -> None:
    policy = Counting()
    batcher = InferenceBatcher(policy)
    client = batcher.client()
    assert client.infer([_obs(3.0)])[0, 0] == 3.0  # no run: a pass of its own
    with pytest.raises(RuntimeError, match="already running"):
        batcher.run([lambda: batcher.run([])])


def test_batched_sampling_gives_each_share_of_rows_the_noise_it_would_get_alone() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicyModel(PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16,
                                              lowdim_feature_dim=8), 7, 3).eval()
    obs = torch.randn(3, 2, 7)
    alone = [model.sample(obs[i:i + 1], {}, torch.Generator().manual_seed(10 + i), 5)
             for i in range(3)]
    together = model.sample(obs, {}, [torch.Generator().manual_seed(10 + i) for i in range(3)],
                            5)
    torch.testing.assert_close(together, torch.cat(alone), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="do not split"):
        model.sample(obs, {}, [torch.Generator(), torch.Generator()], 5)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("side-by-side")
    record_demos(root / "demos", 2, seconds=2.0)
    return train([root / "demos"], tiny(steps=12), root / "policy.pt").checkpoint


def _actions(folder: Path) -> dict[int, np.ndarray]:
    return {read_meta(p).seed or 0: load_episode(p).steps["action"]
            for p in find_episode_dirs([folder])}


def test_episodes_side_by_side_are_the_episodes_run_one_by_one(checkpoint: Path,
                                                                tmp_path: Path) -> None:
    """Same seeds, same checkpoint, with the simulated operator taking over: one by one in
    one process, and side by side in two. The recorded commands agree to float rounding
    (the batched pass adds in another order) and every summary is the same."""
    seeds = range(300, 304)

    def rollouts(name: str, workers: int, side_by_side: int) -> list:
        spec = RolloutSpec("pick", checkpoint, "test", "simulated", tmp_path / name,
                           episode_seconds=1.5, doubt_samples=2)
        return run_episodes(spec, seeds, workers, side_by_side=side_by_side)

    alone = rollouts("alone", 1, 1)
    together = rollouts("together", 2, 2)
    assert [(s.seed, s.steps, s.human_steps, s.interventions, s.success, s.subtasks)
            for s in alone] == [(s.seed, s.steps, s.human_steps, s.interventions, s.success,
                                 s.subtasks) for s in together]
    a, b = _actions(tmp_path / "alone"), _actions(tmp_path / "together")
    assert sorted(a) == sorted(b) == list(seeds)
    for seed in seeds:
        np.testing.assert_allclose(a[seed], b[seed], atol=1e-4)


def test_evaluation_side_by_side_matches_one_episode_at_a_time(checkpoint: Path) -> None:
    one = evaluate(checkpoint, "pick", 3, seed=500, split="test", workers=1, side_by_side=1,
                   episode_seconds=1.0)
    many = evaluate(checkpoint, "pick", 3, seed=500, split="test", workers=1,
                    episode_seconds=1.0)
    assert one == replace(many, sim_wall_factor=one.sim_wall_factor)


def test_the_evaluate_command_shows_its_episodes_go_by(checkpoint: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    from robocopilot.cli import main

    assert main(["evaluate", "--checkpoint", str(checkpoint), "--task", "pick", "--episodes",
                 "2", "--seed", "500", "--workers", "1", "--episode-seconds", "1.0",
                 "--json"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])  # stdout: the summary alone
    assert summary["episodes"] == 2
    successes = round(summary["success_rate"] * 2)
    # The bar, on stderr: episodes done of all, and the success so far.
    assert "evaluating on pick" in err and "2/2" in err and f"success {successes}/2" in err
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--task", "pick",
                 "--episode-seconds", "0"]) == 2
    assert "--episode-seconds must be positive" in capsys.readouterr().err
    # What the policy observes is the checkpoint's: a switch that says otherwise is refused.
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--task", "pick",
                 "--obs", "cameras"]) == 2
    assert "observes state, not cameras" in capsys.readouterr().err
