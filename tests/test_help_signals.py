"""Help-request candidates scored against where the operator took over
(learning/help_signals.py): the scoring on episodes made up step by step, then every signal
computed by a trained checkpoint on a recorded DAgger episode, through the command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_learning_helpers import record_demos, tiny

from learning.help_signals import (
    SIGNALS,
    EpisodeSignals,
    at_threshold,
    auc,
    compare,
    operating_point,
    roc,
)

ROOT = Path(__file__).resolve().parents[1]
DT = 0.05


def made_up(signal: np.ndarray, takeover: int | None, rng: np.random.Generator
            ) -> EpisodeSignals:
    """The policy drives until ``takeover`` (then the person, for 20 steps)."""
    n = len(signal)
    policy = np.ones(n, bool)
    takeovers = []
    if takeover is not None:
        policy[takeover:takeover + 20] = False
        takeovers = [takeover]
    noise = rng.normal(0, 0.01, n)
    return EpisodeSignals("e", np.arange(n) * DT, policy, takeovers,
                          {"spread": signal, "denoising": signal + noise,
                           "consecutive": np.where(np.arange(n) < 8, np.nan, signal)},
                          np.column_stack([signal, signal / 2]), np.abs(noise))


def test_a_request_before_a_take_over_is_right_and_elsewhere_a_false_alarm() -> None:
    rng = np.random.default_rng(0)
    signal = np.full(120, 0.1)
    signal[50] = 0.9  # 1 s before the take-over at step 70: within its 2 s window
    signal[5] = 0.7  # far from it: a false alarm above 0.7's threshold
    episode = made_up(signal, 70, rng)
    curve = roc([(episode, signal)], window=2.0)
    quiet = 120 - 20 - 40  # policy steps outside the person's and the window's
    assert curve.takeovers == 1 and curve.quiet_steps == quiet
    assert at_threshold([(episode, signal)], 2.0, 0.5) == (1.0, 1 / quiet)
    assert at_threshold([(episode, signal)], 2.0, 0.8) == (1.0, 0.0)
    assert at_threshold([(episode, signal)], 2.0, 0.95) == (0.0, 0.0)
    threshold, recall, alarms = operating_point(curve, max_false_alarms=0.0)
    assert 0.7 <= threshold < 0.9 and (recall, alarms) == (1.0, 0.0)
    assert auc(curve) == pytest.approx(1.0)
    # A request exactly at the threshold is not raised: only above it.
    assert at_threshold([(episode, signal)], 2.0, 0.9) == (0.0, 0.0)


def test_a_signal_not_yet_defined_anywhere_foretells_nothing_and_raises_nothing() -> None:
    # An own-scale signal before its checkpoint has enough history is NaN at every step:
    # the ROC then has one point, no request at all, rather than no operating point.
    episode = made_up(np.full(120, 0.1), 70, np.random.default_rng(0))
    undefined = np.full(120, np.nan)
    curve = roc([(episode, undefined)], window=2.0)
    assert curve.recall == [0.0] and curve.false_alarms == [0.0]
    assert operating_point(curve, max_false_alarms=0.1)[1:] == (0.0, 0.0)
    assert at_threshold([(episode, undefined)], 2.0, 0.5) == (0.0, 0.0)


def test_signals_survive_their_json_with_the_gaps_in_them() -> None:
    e = made_up(np.linspace(0, 1, 30), 10, np.random.default_rng(1))
    back = EpisodeSignals.from_dict(json.loads(json.dumps(e.to_dict())))
    np.testing.assert_array_equal(back.signals["consecutive"], e.signals["consecutive"])
    assert np.isnan(back.signals["consecutive"][:8]).all()
    np.testing.assert_array_equal(back.policy, e.policy)
    assert back.takeovers == e.takeovers and back.arm_spread.shape == (30, 2)


def test_a_signal_that_rises_before_take_overs_is_chosen_and_holds_on_held_out_rounds(
        ) -> None:
    """Rising 1 s before each take-over (with noise) and low elsewhere: calibrated at 10 %
    false alarms, it foretells the held-out take-overs too; the classifier learns it."""
    rng = np.random.default_rng(2)

    def episodes(count: int) -> list[EpisodeSignals]:
        out = []
        for _ in range(count):
            takeover = int(rng.integers(60, 140))
            signal = rng.normal(0.1, 0.03, 200)
            signal[takeover - 20:takeover] += 0.3
            out.append(made_up(signal, takeover, rng))
        return out

    results = {r.signal: r for r in compare(episodes(30), episodes(15), 2.0, 0.10)}
    assert list(results) == list(SIGNALS)
    for name in ("spread", "classifier"):
        r = results[name]
        assert r.calibration[1] <= 0.10 and r.held_out[0] >= 0.9 and r.held_out[1] <= 0.15
        assert r.held_out_auc > 0.9


def test_every_signal_from_a_checkpoint_on_a_recorded_dagger_episode(tmp_path: Path) -> None:
    from learning.train import train

    demos = tmp_path / "demos"
    record_demos(demos, 2, seconds=1.0)
    ckpt = train([demos], tiny(steps=4, val_fraction=0.0), tmp_path / "p.pt").checkpoint
    rounds = tmp_path / "round-01"
    # A DAgger episode, as a round records it: a degraded expert drives, the simulated
    # operator takes over.
    code = ("import sys; sys.argv = ['robocopilot', 'control', '--backend', 'sim', '--task', "
            "'pick', '--policy', 'scripted-degraded', '--episodes', '1', '--out', sys.argv[1], "
            "'--json']; import robocopilot.cli as c; sys.exit(c.main())")
    subprocess.run([sys.executable, "-c", code, str(rounds)], check=True, cwd=ROOT,
                   capture_output=True, timeout=600)
    out = tmp_path / "help"
    done = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "help-signals", "--calibration",
         f"{rounds}={ckpt}", "--held-out", f"{rounds}={ckpt}", "--samples", "3",
         "--out", str(out), "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    record = json.loads(done.stdout.strip().splitlines()[-1])
    assert record["calibration"]["episodes"] == 1 and record["calibration"]["takeovers"] >= 1
    assert [r["signal"] for r in record["results"]] == list(SIGNALS)
    assert (out / "roc.png").stat().st_size > 0 and (out / "results.json").is_file()
    [signals_file] = (out / "signals").iterdir()
    [episode] = [EpisodeSignals.from_dict(d) for d in json.loads(signals_file.read_text())]
    policy = episode.policy
    for name in ("spread", "denoising"):
        values = episode.signals[name]
        assert np.isfinite(values[policy]).all() and (values[policy] >= 0).all()
        assert np.isnan(values[~policy]).all()  # the person's steps are not scored
    assert np.isfinite(episode.arm_spread[policy]).all()
    assert np.isfinite(episode.signals["consecutive"][policy][8:]).any()


def test_own_scale_is_the_median_of_the_last_values_before_each_one() -> None:
    from control.core.own_scale import OwnScale

    scale = OwnScale(size=4, least=2)
    values = np.array([1.0, np.nan, 3.0, 2.0, 10.0, 10.0, 10.0, 10.0, 4.0])
    ratios = scale.ratios(values)
    assert np.isnan(ratios[:3]).all()  # fewer than 2 finite values before; NaN is not one
    assert ratios[3] == pytest.approx(2.0 / 2.0)  # median(1, 3)
    assert ratios[4] == pytest.approx(10.0 / 2.0)  # median(1, 3, 2)
    # The ring forgets: before the last value the reference is (10, 10, 10, 10).
    assert ratios[8] == pytest.approx(4.0 / 10.0) and scale.count == 4
    assert np.isnan(scale.ratio(float("nan")))
    zero = OwnScale(size=3, least=1)
    zero.add(0.0)
    assert np.isnan(zero.ratio(1.0))  # no yardstick in a policy that never doubts
    with pytest.raises(ValueError, match="least <= size"):
        OwnScale(size=2, least=3)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 5.0) | st.just(float("nan")), min_size=1, max_size=40),
       st.integers(1, 8), st.integers(1, 8))
def test_own_scale_matches_the_median_of_its_window(values: list[float], size: int,
                                                    least: int) -> None:
    from control.core.own_scale import OwnScale

    least = min(least, size)
    ratios = OwnScale(size, least).ratios(np.array(values))
    for i, v in enumerate(values):
        before = [x for x in values[:i] if np.isfinite(x)][-size:]
        median = float(np.median(before)) if len(before) >= least else np.nan
        want = v / median if np.isfinite(v) and median > 0 else np.nan
        np.testing.assert_allclose(ratios[i], want, rtol=1e-12, equal_nan=True)


def test_a_threshold_on_its_own_scale_carries_over_to_a_policy_that_doubts_more() -> None:
    """Calibrated on policies whose signal sits at 0.1 and rises to 0.4 before take-overs,
    a raw threshold alarms all the time on a held-out policy at three times that scale;
    the same signal over each policy's own median holds its false alarms."""
    rng = np.random.default_rng(3)

    def episodes(count: int, scale: float, checkpoint: str) -> list[EpisodeSignals]:
        out = []
        for _ in range(count):
            takeover = int(rng.integers(60, 140))
            signal = rng.normal(0.1, 0.02, 200)
            signal[takeover - 20:takeover] += 0.3
            e = made_up(signal * scale, takeover, rng)
            e.checkpoint = checkpoint
            out.append(e)
        return out

    calibration = episodes(15, 1.0, "a.pt") + episodes(15, 1.2, "b.pt")
    results = {r.signal: r for r in compare(calibration, episodes(15, 3.0, "c.pt"), 2.0, 0.10)}
    raw, own = results["spread"], results["spread/own"]
    assert raw.calibration[1] <= 0.10 and own.calibration[1] <= 0.10
    assert raw.held_out[1] > 0.9  # everything the held-out policy does is above it
    assert own.held_out[0] >= 0.9 and own.held_out[1] <= 0.15
