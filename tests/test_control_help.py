"""The copilot asks for help: the policy's doubt, the control process's help request, the
simulated operator answering it, and the threshold calibrated from recorded take-overs."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_learning_helpers import record_demos, tiny

from contract.episode import Source, load_episode
from control.core.controller import ControllerConfig
from control.operators.simulated import OperatorConfig
from control.policy.runner import RunnerConfig
from control.policy.scripted import ExpertPolicy
from control.robot import models
from control.session import ControlSession, SimRunConfig
from control.tasks import make_task
from control.tasks.base import Observation
from learning.doubt import calibrate, choose_threshold
from learning.policy_adapter import doubt, load_policy
from learning.train import train

LOW, HIGH = 0.01, 0.5  # rad: sure, unsure


class UnsureAfter:
    """The expert, reporting a doubt that jumps at ``after`` seconds."""

    def __init__(self, after: float) -> None:
        self.inner = ExpertPolicy(make_task("pick"), models.follower())
        self.after = after
        self.last_doubt: float | None = None
        self.last_doubt_arm: str | None = None

    @property
    def obs_horizon(self) -> int:
        return self.inner.obs_horizon

    @property
    def action_dt(self) -> float:
        return self.inner.action_dt

    def infer(self, history: Sequence[Observation]) -> np.ndarray:
        self.last_doubt = HIGH if history[-1].time >= self.after else LOW
        self.last_doubt_arm = "right"
        return self.inner.infer(history)


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 6), st.floats(0.0, 2.0), st.integers(0, 1000))
def test_doubt_is_zero_for_agreeing_samples_and_scales_with_their_spread(
        k: int, scale: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(1, 16, 20))
    assert doubt(np.repeat(base, k, axis=0), range(14), 8) == pytest.approx(0.0, abs=1e-12)
    spread = rng.normal(size=(k, 16, 20))
    one = doubt(base + spread, range(14), 8)
    assert doubt(base + scale * spread, range(14), 8) == pytest.approx(scale * one, rel=1e-9,
                                                                        abs=1e-12)
    # Only the arm joints of the actions that will run count.
    wild = base + spread
    wild[:, 8:] += 100.0
    wild[:, :, 14:] += 100.0
    assert doubt(wild, range(14), 8) == pytest.approx(one)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=20),
       st.lists(st.floats(0, 1), max_size=40))
def test_the_threshold_is_the_best_separating_one(hits: list[float], quiet: list[float]
                                                  ) -> None:
    threshold, recall, alarms = choose_threshold(hits, quiet)
    assert recall == pytest.approx(np.mean(np.array(hits) > threshold))
    assert alarms == pytest.approx(np.mean(np.array(quiet) > threshold) if quiet else 0.0)
    for t in [*hits, *quiet, -1.0, 2.0]:  # no other cut does better
        r = np.mean(np.array(hits) > t)
        a = np.mean(np.array(quiet) > t) if quiet else 0.0
        assert r - a <= recall - alarms + 1e-9


def test_separable_doubts_give_a_threshold_between_them() -> None:
    threshold, recall, alarms = choose_threshold([0.4, 0.5, 0.45], [0.01, 0.02, 0.05])
    assert 0.05 <= threshold < 0.4 and recall == 1.0 and alarms == 0.0
    with pytest.raises(ValueError, match="no take-over"):
        choose_threshold([], [0.1])


def test_the_copilot_asks_the_operator_answers_and_the_threshold_is_learned(
        tmp_path: Path) -> None:
    config = SimRunConfig(
        task="pick", episodes=2, runner=RunnerConfig(replan_every=1), episode_seconds=3.0,
        controller=ControllerConfig(help_threshold=0.1),
        # Never disagrees with itself, never loses patience: only the request makes it act.
        operator_config=OperatorConfig(answer_help=True, patience=None, epsilon=10.0))
    session = ControlSession(config, UnsureAfter(after=1.0))  # type: ignore[arg-type]
    session.record_to(tmp_path, operator="simulated")
    summaries = session.run()
    session.close()
    for s in summaries:
        assert s.help_requests >= 1 and s.interventions >= 1
        assert s.interventions_after_help == s.interventions  # every take-over was asked for
        assert any(a.startswith("help: the policy is unsure of the right arm (doubt 0.500 rad, "
                            "5.0× the help threshold 0.100)") for a in s.alerts), s.alerts
        episode = load_episode(Path(s.saved or ""))
        doubts = episode.steps["policy_doubt"].reshape(-1)
        source, t = episode.steps["source"], episode.steps["t"]
        policy = source == Source.POLICY
        assert np.isnan(doubts[0])  # the first chunk was still on its way
        assert np.all(doubts[policy & (t < 0.9)][1:] == pytest.approx(LOW))
        assert (source[t > 1.2] == Source.HUMAN).any()
    cal = calibrate([tmp_path], window=0.5)
    assert LOW <= cal.threshold < HIGH and cal.recall == 1.0 and cal.false_alarm_rate == 0.0
    assert cal.takeovers >= 2


def test_a_checkpoint_reports_its_doubt_when_asked_to_sample_several(tmp_path: Path) -> None:
    demos = record_demos(tmp_path / "demos", 2, seconds=1.0)
    ckpt = train(demos, tiny(steps=4, val_fraction=0.0), tmp_path / "p.pt").checkpoint
    from control.tasks.env import TaskEnv

    env = TaskEnv(make_task("pick"))
    history = [env.reset(0)]
    plain = load_policy(ckpt, device="cpu")
    plain.infer(history)
    assert plain.last_doubt is None
    unsure = load_policy(ckpt, device="cpu", doubt_samples=4)
    chunk = unsure.infer(history)
    assert chunk.shape == (16, 20)
    assert unsure.last_doubt is not None and unsure.last_doubt > 0  # barely trained: scattered
    # The arm it names spreads as much as the doubt says (the doubt is over both arms).
    assert unsure.last_doubt_arm in ("left", "right") and plain.last_doubt_arm is None
    with pytest.raises(ValueError, match="doubt_samples"):
        load_policy(ckpt, device="cpu", doubt_samples=0)
    env.sim.close()
