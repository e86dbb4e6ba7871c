"""From one action chunk to the next while inference takes time (control.policy.chunking):
synchronous, naive asynchronous and real-time chunking, on chunks whose actions ramp, the
way a policy's do, computed from a state that is as old as the inference took."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.policy.chunking import ActionChunk, ChunkSchedule

DT = 0.05
# Actions per chunk: 1.6 s, twice the longest inference delay here (2 × the 0.4 s action
# horizon), so that a chunk asked for can land before the one executing runs out.
H = 32


def ramp(t0: float, start: float, slope: float = 0.2) -> ActionChunk:
    """A chunk whose two joints move at ``slope`` rad/s from ``start``."""
    values = start + slope * DT * np.arange(H)
    return ActionChunk(t0, DT, np.stack([values, -values], axis=1))


def run(mode: str, latency: float, seconds: float = 3.0, replan: int = 8,
        disagree: float = 0.05) -> ChunkSchedule:
    """A policy loop at DT: ask every ``replan`` actions, land ``latency`` later. Each new
    chunk starts from the state it was asked in. Executed asynchronously, the robot has
    moved on meanwhile, and it lands ``disagree`` rad off the motion; synchronously the robot
    waited where it was asked; with real-time chunking it is inpainted on the committed
    prefix (it agrees with it)."""
    schedule = ChunkSchedule(mode, blend_steps=4)
    schedule.accept(ramp(0.0, 0.0), 0.0)
    pending: list[tuple[float, ActionChunk]] = []
    asked = 0.0
    for k in range(int(seconds / DT)):
        t = k * DT
        if pending and t >= pending[0][0] - 1e-9:
            schedule.accept(pending.pop(0)[1], t)
            if mode == "sync":
                asked = t  # its actions run from here: the next is due after as many
        out, _ = schedule.action(t)
        assert out is not None, f"{mode}: nothing to execute at {t:.2f} s"
        assert out is not None
        if not pending and t - asked >= replan * DT - 1e-9:
            asked = t
            prefix = schedule.prefix(t, latency, H)
            schedule.requested(t)
            start = float(out[0]) + (disagree if mode == "async" else 0.0)
            new = ramp(t, start)
            if prefix is not None:  # what the policy's inpainting gives
                actions = new.actions.copy()
                w = np.zeros(H)
                w[:len(prefix.weights)] = prefix.weights
                actions[:len(prefix.actions)] = (w[:len(prefix.actions), None] * prefix.actions
                                                 + (1 - w[:len(prefix.actions), None])
                                                 * actions[:len(prefix.actions)])
                new = ActionChunk(t, DT, actions)
            pending.append((t + latency, new))
    return schedule


@pytest.mark.parametrize("factor", [0.5, 1.0, 2.0])
def test_real_time_chunking_neither_jumps_nor_stands_where_the_others_do(factor: float
                                                                         ) -> None:
    latency = factor * 8 * DT  # the action horizon's duration, times factor
    sync, naive, rtc = (run(m, latency) for m in ("sync", "async", "rtc"))
    step = 0.2 * DT  # the motion's own change per action
    assert sync.switches and naive.switches and rtc.switches
    assert max(s.jump for s in sync.switches) <= step + 1e-9  # it stood still instead
    assert sync.waited >= (latency - DT) * len(sync.switches) - 1e-9  # held, per chunk
    assert max(s.jump for s in naive.switches) >= 0.05 - step  # the disagreement
    assert naive.waited == 0.0
    assert max(s.jump for s in rtc.switches) <= max(s.jump for s in sync.switches) + 1e-9
    assert rtc.waited == 0.0 and not any(s.late for s in rtc.switches)


def test_a_chunk_later_than_the_last_one_lasts_holds_its_last_action() -> None:
    """With real-time chunking a late chunk never leaves the robot without a command: the
    old chunk's last action holds (counted as standing), and the switch says it was late.
    Naive asynchronous execution has nothing to give meanwhile."""
    for mode in ("rtc", "async"):
        schedule = ChunkSchedule(mode)
        first = ramp(0.0, 0.0)
        schedule.accept(first, 0.0)
        schedule.action(first.end - DT)
        late_at = first.end + 0.3
        out, standing = schedule.action(late_at)
        if mode == "async":
            assert out is None and standing and schedule.ran_out(late_at)
            assert schedule.waited > 0  # the loop held position meanwhile
            continue
        assert out is not None and standing and schedule.ran_out(late_at)
        np.testing.assert_allclose(out, first.actions[-1])
        schedule.accept(ramp(late_at, float(first.actions[-1][0])), late_at + DT)
        schedule.action(late_at + DT)
        assert schedule.switches[-1].late and schedule.waited > 0


@settings(deadline=None, max_examples=40)
@given(st.floats(0.0, 1.0), st.integers(1, 16), st.integers(0, 6))
def test_the_prefix_commits_what_runs_before_the_landing_and_fades_after(
        latency: float, horizon: int, blend: int) -> None:
    schedule = ChunkSchedule("rtc", blend_steps=blend)
    schedule.accept(ramp(0.0, 0.0), 0.0)
    t = 0.2
    prefix = schedule.prefix(t, latency, horizon)
    assert prefix is not None
    n = len(prefix.actions)
    assert n == min(horizon, H - 4)  # the old chunk's actions from t to its last
    np.testing.assert_allclose(prefix.actions[0], schedule.chunk.at(t))
    committed = min(n, int(np.ceil(latency / DT)) + 1 + blend)
    assert (prefix.weights[:committed] == 1.0).all()
    assert (np.diff(prefix.weights) <= 1e-12).all() and (prefix.weights >= 0).all()
    assert n == committed or prefix.weights[-1] < 1.0


def test_other_modes_have_no_prefix_and_bad_settings_are_refused() -> None:
    for mode in ("sync", "async"):
        schedule = ChunkSchedule(mode)
        schedule.accept(ramp(0.0, 0.0), 0.0)
        assert schedule.prefix(0.1, 0.2, H) is None
    with pytest.raises(ValueError, match="one of sync, async, rtc"):
        ChunkSchedule("eager")
    with pytest.raises(ValueError, match="negative"):
        ChunkSchedule("rtc", blend_steps=-1)


def test_the_runner_executes_each_mode_through_the_control_loop(tmp_path: Path) -> None:
    """The modes as the control process runs them: the task's expert as the policy (its
    action held over a chunk of 32), a chunk landing 0.2 s after it was asked for
    (simulated time), four actions executed per chunk. Synchronous execution stands for
    every chunk; the others never stand, and real-time chunking's blend jumps no more than
    the naive switch. The recorded episode holds each switch and each standing step."""
    from contract.episode import load_episode
    from control.policy.chunking import ChunkSwitch
    from control.policy.runner import RunnerConfig
    from control.policy.scripted import ExpertPolicy
    from control.robot import models
    from control.session import ControlSession, SimRunConfig
    from control.tasks import make_task

    class LongChunks(ExpertPolicy):
        def infer(self, history):  # type: ignore[no-untyped-def]
            return np.repeat(super().infer(history)[:1], H, axis=0)

    seen = {}
    for mode in ("sync", "async", "rtc"):
        runner = RunnerConfig(replan_every=4, simulated_latency=0.2, mode=mode)
        session = ControlSession(SimRunConfig(task="pick", operator="none", seed=3,
                                              episode_seconds=3.0, runner=runner),
                                 LongChunks(make_task("pick"), models.follower()))
        session.record_to(tmp_path / mode, operator="none")
        try:
            session.run()
            assert session.runner is not None
            seen[mode] = session.runner.schedule
        finally:
            session.close()
        [episode] = [load_episode(p.parent) for p in (tmp_path / mode).rglob("episode.json")]
        switch = episode.steps["chunk_switch"].reshape(-1)
        standing = episode.steps["chunk_standing"].reshape(-1)
        schedule = seen[mode]
        # Every switch the schedule counted is on a recorded step (the policy rate is the
        # action rate), and none was late: the next chunk was asked for in time.
        assert (switch == ChunkSwitch.ON_TIME).sum() == len(schedule.switches)
        assert not (switch == ChunkSwitch.LATE).any()
        stood = standing.sum() / episode.meta.fps
        if mode == "sync":
            assert stood >= 0.15 * len(schedule.switches)
        else:
            assert not standing.any()
    assert all(len(s.switches) >= 5 for s in seen.values())
    assert seen["sync"].waited >= 0.15 * len(seen["sync"].switches)
    assert seen["async"].waited == 0.0 and seen["rtc"].waited == 0.0
    assert max(s.jump for s in seen["rtc"].switches) <= max(
        s.jump for s in seen["async"].switches) + 1e-9


def test_a_trained_policy_inpaints_the_prefix_the_runner_commits(tmp_path: Path) -> None:
    """Real-time chunking end to end with a trained diffusion policy: the runner hands each
    request the actions that run before the new chunk lands, and the chunk the network
    samples begins with exactly those; naive asynchronous execution asks without a prefix.
    The policy's doubt is still measured, over what the samples are free to choose."""
    from test_learning_helpers import record_demos, tiny

    from control.policy.runner import RunnerConfig
    from control.session import ControlSession, SimRunConfig
    from learning.policy_adapter import load_policy
    from learning.train import train

    record_demos(tmp_path / "demos", 2, seconds=2.0)
    checkpoint = train([tmp_path / "demos"], tiny(steps=12), tmp_path / "policy.pt").checkpoint

    class Watched:
        """The loaded policy, each inpainting request and its answer noted."""

        def __init__(self) -> None:
            self.policy = load_policy(checkpoint, num_inference_steps=4, doubt_samples=3)
            self.plain = 0
            self.inpainted: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
            self.doubts: list[float | None] = []

        def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
            return getattr(self.policy, name)

        def infer(self, history):  # type: ignore[no-untyped-def]
            self.plain += 1
            return self.policy.infer(history)

        def infer_with_prefix(self, history, prefix, weights):  # type: ignore[no-untyped-def]
            chunk = self.policy.infer_with_prefix(history, prefix, weights)
            self.inpainted.append((prefix, weights, chunk))
            self.doubts.append(self.policy.last_doubt)
            return chunk

    seen = {}
    for mode in ("async", "rtc"):
        watched = Watched()
        runner = RunnerConfig(replan_every=4, simulated_latency=0.2, mode=mode)
        session = ControlSession(SimRunConfig(task="pick", operator="none", seed=5,
                                              episode_seconds=2.0, runner=runner), watched)
        try:
            session.run()
        finally:
            session.close()
        seen[mode] = watched
    assert seen["async"].plain >= 4 and seen["async"].inpainted == []
    rtc = seen["rtc"]
    assert rtc.plain == 1 and len(rtc.inpainted) >= 3  # only the first chunk has no prefix
    lower, upper = rtc.policy._lower, rtc.policy._upper
    departed = []
    for prefix, weights, chunk in rtc.inpainted:
        committed = int((weights == 1.0).sum())
        # The landing at 0.2 s is 4 actions at 20 Hz: at least those are committed.
        assert committed >= 5 and (weights[:committed] == 1.0).all()
        joints = len(lower)
        expected = prefix[:committed].copy()
        expected[:, :joints] = np.clip(expected[:, :joints], lower, upper)
        np.testing.assert_allclose(chunk[:committed], expected, atol=1e-4)
        # Past the commitment the network samples its own actions, not a copy of the old.
        departed.append(float(np.abs(chunk[committed:len(prefix)]
                                     - prefix[committed:]).max(initial=0.0)))
    assert max(departed) > 0.05
    # Three samples inpaint each prefix: their spread after it is the doubt the copilot's
    # help request reads (it had none under real-time chunking).
    assert all(d is not None and np.isfinite(d) and d >= 0 for d in rtc.doubts)
    assert max(d for d in rtc.doubts if d is not None) > 0


@pytest.mark.parametrize("mode", ["async", "rtc"])
def test_a_policy_asked_at_every_action_is_followed_without_falling_behind(mode: str) -> None:
    """A policy whose chunk is one action (the tasks' experts, asked at every action): its
    command tracks a joint moving at 0.5 rad/s. Real-time chunking's blend has to end before
    the next chunk lands, or the robot keeps executing the chunk before last; it then lags
    no more than the naive switch does."""
    from control.policy.runner import PolicyRunner, RunnerConfig
    from control.tasks.base import Observation

    speed = 0.5

    class Tracking:
        obs_horizon = 1
        action_dt = DT

        def infer(self, history):  # type: ignore[no-untyped-def]
            return np.array([[speed * history[-1].time, 0.0]])

    runner = PolicyRunner(Tracking(), 2, np.full(2, -10.0), np.full(2, 10.0),
                          RunnerConfig(simulated_latency=0.01, mode=mode))
    assert runner.replan_every == 1
    lags = []
    for k in range(60):
        t = k * DT
        zero = np.zeros(2)
        runner.observe(Observation(t, zero, zero, np.zeros(3), np.zeros(3), {}))
        for sub in range(5):  # the joint loop, 5 times per action here
            now = t + sub * DT / 5
            action = runner.proposal(now)
            if action is not None and k >= 10:
                lags.append(speed * now - float(action[0]))
    # The newest chunk was asked for at most one action ago and lands 10 ms after: the
    # command is at most one action period plus that behind the motion it tracks.
    assert len(lags) == 50 * 5
    assert max(lags) <= speed * (DT + 0.01 + DT / 5) + 1e-9
