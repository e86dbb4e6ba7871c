"""`robocopilot teach` and `evaluate`: Algorithm 1 end to end on real simulated episodes
(a tiny network and short episodes, so the whole loop runs in well under a minute)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_learning_helpers import tiny

from contract.episode import Source, load_episode, read_meta
from learning.checkpoint import load_checkpoint
from learning.dagger import TeachConfig, TeachResult, teach
from learning.dataset import find_episode_dirs
from learning.evaluate import evaluate

Taught = tuple[TeachConfig, Path, TeachResult, list[str]]
EPISODE_S = 2.5  # every rollout is cut here: long enough for the operator to step in


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Taught:
    out = tmp_path_factory.mktemp("teach")
    config = TeachConfig(task="pick", warmup=2, rounds=1, episodes_per_round=2, eval_episodes=2,
                         train=tiny(steps=16), finetune_steps=8, workers=2,
                         episode_seconds=EPISODE_S, doubt_samples=2)
    lines: list[str] = []
    result = teach(config, out, say=lines.append)
    return config, out, result, lines


def test_teach_aggregates_rounds_and_fine_tunes_the_previous_policy(taught: Taught) -> None:
    _, out, result, lines = taught
    warm, round1 = result.rows
    assert (warm.method, warm.round, warm.trajectories) == ("continual", 0, 2)
    assert (round1.method, round1.round, round1.trajectories) == ("continual", 1, 4)
    # The warm-up is all demonstration; the round's numbers are those of its recordings.
    assert warm.human_fraction == 1.0 and warm.interventions_per_episode is None
    recorded = [read_meta(p) for p in find_episode_dirs([out / "round-01"])]
    assert len(recorded) == 2
    assert all(m.round_id == "round-01" for m in recorded)
    steps = sum(m.num_steps for m in recorded)
    human = sum(m.num_human_steps for m in recorded)
    assert round1.human_fraction == pytest.approx(human / steps)
    # An untrained policy is far from the expert: the operator steps in at once.
    assert round1.interventions_per_episode is not None and round1.interventions_per_episode >= 1
    assert 0 < human < steps  # the policy drove the first steps, the person the rest
    one = load_episode(find_episode_dirs([out / "round-01"])[0])
    assert one.steps["source"][0] == Source.POLICY and (one.steps["source"] == Source.HUMAN).any()
    # Continual: round 1 fine-tunes the warm-up policy on everything collected so far.
    ckpt = load_checkpoint(Path(round1.checkpoint))
    assert ckpt.training["init_checkpoint"]["episode_ids"] == load_checkpoint(
        Path(warm.checkpoint)).training["episode_ids"]
    assert len(ckpt.training["episode_ids"]) + len(ckpt.training["val_episode_ids"]) == 4
    assert ckpt.training["steps"] == 8
    # Every policy is evaluated on the same held-back seeds, never collected.
    for row in result.rows:
        assert 0.0 <= row.success_ci95[0] <= row.success <= row.success_ci95[1] <= 1.0
    evaluated = {json.loads(p.read_text())["episodes"] for p in out.glob("*.eval.json")}
    assert evaluated == {2}
    # The rounds recorded the policy's doubt; the help threshold came from the take-overs.
    assert result.help is not None and result.help["takeovers"] >= 1
    assert 0.0 <= result.help["recall"] <= 1.0 and result.help["threshold"] > 0
    doubts = one.steps["policy_doubt"].reshape(-1)
    assert np.isfinite(doubts[one.steps["source"] == Source.POLICY][1:]).all()
    saved = json.loads((out / "teach.json").read_text())
    assert [r["round"] for r in saved["rows"]] == [0, 1]
    assert any("take-overs" in line for line in lines)


def test_a_finished_teach_run_is_reused_not_redone(taught: Taught) -> None:
    config, out, result, _ = taught
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    lines: list[str] = []
    # With another number of worker processes too: each episode is seeded on its own.
    again = teach(replace(config, workers=config.workers + 1), out, say=lines.append)
    assert again.rows == result.rows
    assert not any("training" in line or "evaluating" in line for line in lines)
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items() if p.name != "teach.json")


def test_teach_refuses_an_output_directory_of_another_run(taught: Taught) -> None:
    config, out, _, _ = taught
    with pytest.raises(ValueError, match="another configuration"):
        teach(replace(config, rounds=3), out, say=lambda _: None)


def test_an_interrupted_collection_is_collected_again(tmp_path: Path, taught: Taught) -> None:
    config, out, result, _ = taught
    # A copy of the run whose round-1 collection was cut short (no done mark, one episode).
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(out, copy, symlinks=True)
    (copy / "round-01" / ".collected").unlink()
    shutil.rmtree(find_episode_dirs([copy / "round-01"])[0])
    for stale in ("continual-01.pt", "continual-01.eval.json", "teach.json"):
        (copy / stale).unlink()
    lines: list[str] = []
    again = teach(config, copy, say=lines.append)
    assert len(find_episode_dirs([copy / "round-01"])) == 2
    assert any("training continual-01.pt" in line for line in lines)
    assert not any("training continual-00.pt" in line for line in lines)
    # Same seeds, same recorded data: the round's statistics come out the same.
    assert again.rows[1].human_fraction == result.rows[1].human_fraction


def test_evaluation_is_the_same_whichever_process_runs_an_episode(taught: Taught) -> None:
    _, out, _, _ = taught
    checkpoint = out / "continual-00.pt"
    serial = evaluate(checkpoint, "pick", 3, seed=500, split="test", workers=1,
                      episode_seconds=1.0)
    parallel = evaluate(checkpoint, "pick", 3, seed=500, split="test", workers=2,
                        episode_seconds=1.0)
    assert serial == replace(parallel, sim_wall_factor=serial.sim_wall_factor)
    assert serial.episodes == 3 and serial.split == "test"


def test_teach_command_refuses_bad_arguments(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "robocopilot.cli", "teach", *args],
                              capture_output=True, text=True, timeout=60)

    bad_task = run("--task", "juggling", "--out", str(tmp_path / "a"))
    assert bad_task.returncode == 2 and "unknown task 'juggling'" in bad_task.stderr
    bad_rounds = run("--task", "pick", "--rounds", "-1")
    assert bad_rounds.returncode == 2 and "must not be negative" in bad_rounds.stderr
    bad_rule = run("--task", "pick", "--scratch-epochs", "0", "--out", str(tmp_path / "a"))
    assert bad_rule.returncode == 2 and "must be a positive number" in bad_rule.stderr
    assert not (tmp_path / "a").exists()


def test_the_report_plots_a_run_in_which_every_policy_failed(tmp_path: Path) -> None:
    """0 of 50 everywhere (transport's first policies): the error bars reach exactly to 0,
    never a rounding error below it, which matplotlib refuses."""
    from contract.intervals import wilson_interval
    from learning.dagger import Row
    from robocopilot.teach_report import plot

    rows = [Row(method, r, 10 + 5 * r, 1.0 if r == 0 else 0.4, None if r == 0 else 1.0, 1.0,
                100, 1000, 0.0, wilson_interval(0, 50), {"lift": 0.0}, f"{method}-{r}.pt", 1.0)
            for method in ("continual", "batched", "offline") for r in range(3)]
    plot(TeachResult(TeachConfig(task="transport"), rows), tmp_path / "teach.png")
    assert (tmp_path / "teach.png").stat().st_size > 10_000
