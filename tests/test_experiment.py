"""`robocopilot experiment paper`: the reduction over seeds as pure arithmetic, and the whole
experiment end to end on a tiny network and short episodes (every method at every budget,
held-out evaluation, resumable, JSON + markdown + plot)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_learning_helpers import tiny

from learning.checkpoint import load_checkpoint
from learning.dagger import Row, TeachConfig, TeachResult
from learning.experiment import ExperimentConfig, aggregate, run
from robocopilot import experiment_report


def _row(method: str, round_: int, trajectories: int, success: float) -> Row:
    return Row(method, round_, trajectories, 0.5, None, 1.0, trajectories * 10,  # type: ignore[arg-type]
               trajectories * 40, success, (0.0, 1.0), {"lift": success + 0.1}, "x.pt", 1.0)


def test_aggregate_is_mean_and_standard_error_over_seeds() -> None:
    seeds = [TeachResult(TeachConfig(), [_row("continual", 0, 10, s0), _row("continual", 1, 15, s1),
                                         _row("batched", 1, 15, s1 / 2),
                                         _row("offline", 1, 15, s1 / 4)])
             for s0, s1 in ((0.2, 0.4), (0.4, 0.8))]
    cells = {(c.method, c.trajectories): c for c in aggregate(seeds)}
    # At the warm-up budget the three methods are one policy.
    assert {m for m, t in cells if t == 10} == {"continual", "batched", "offline"}
    warm = cells[("offline", 10)]
    assert warm.success_mean == pytest.approx(0.3) and warm.seeds == 2
    assert warm.success_stderr == pytest.approx(0.1)  # sd 0.1414 / sqrt(2)
    assert cells[("continual", 15)].success_mean == pytest.approx(0.6)
    assert cells[("batched", 15)].success_mean == pytest.approx(0.3)
    assert cells[("continual", 15)].human_fraction == pytest.approx(0.25)  # 150 of 600
    assert cells[("continual", 15)].transitions == 600
    assert cells[("continual", 15)].subtasks == {"lift": pytest.approx(0.7)}
    assert [c.method for c in aggregate(seeds)][:2] == ["offline", "offline"]


def test_wall_time_adds_up_over_invocations_and_counts_a_stopped_one(tmp_path: Path) -> None:
    now = [100.0]
    first = experiment_report.WallClock(tmp_path / "exp", clock=lambda: now[0])
    now[0] += 30.0
    first.save()  # its last progress line
    now[0] += 5.0  # then it was stopped: these 5 s are not on record
    second = experiment_report.WallClock(tmp_path / "exp", clock=lambda: now[0])
    now[0] += 20.0
    assert second.save() == pytest.approx(50.0)
    assert experiment_report.WallClock(tmp_path / "exp").before == pytest.approx(50.0)
    assert [p.name for p in (tmp_path / "exp").iterdir()] == ["wall-seconds.json"]


def test_bad_experiment_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="rise"):
        ExperimentConfig(task="pick", budgets=(10, 10))
    with pytest.raises(ValueError, match="seeds"):
        ExperimentConfig(task="pick", seeds=0)
    bad = subprocess.run([sys.executable, "-m", "robocopilot.cli", "experiment", "paper",
                          "--task", "pick", "--budgets", "10,5"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "rising" in bad.stderr


def test_the_experiment_runs_every_method_at_every_budget_and_resumes(tmp_path: Path) -> None:
    config = ExperimentConfig(task="pick", seeds=1, budgets=(2, 3), eval_episodes=2,
                              train=tiny(steps=16), finetune_steps=8, episode_seconds=2.5)
    lines: list[str] = []
    result = run(config, tmp_path, say=lines.append)
    cells = {(c.method, c.trajectories) for c in result.cells}
    assert cells == {(m, b) for m in ("offline", "continual", "batched") for b in (2, 3)}
    [seed] = result.runs
    rows = {(r.method, r.trajectories): r for r in seed.rows}
    # Batched DAgger: from scratch on the round's aggregate; Offline BC: demonstrations only.
    batched = load_checkpoint(Path(rows[("batched", 3)].checkpoint)).training
    assert batched["init_checkpoint"] is None
    assert len(batched["episode_ids"]) + len(batched["val_episode_ids"]) == 3
    assert rows[("offline", 3)].human_fraction == 1.0
    assert rows[("continual", 3)].human_fraction < 1.0
    assert all(json.loads(p.read_text())["split"] == "test"
               for p in (tmp_path / "seed-0").glob("*.eval.json"))
    assert all(line.startswith("[seed 1/1] ") for line in lines)
    # The reports.
    data = {**result.to_dict(), "wall_seconds_total": result.wall_seconds, "machine": "test"}
    text = experiment_report.markdown(data)
    assert "| Continual DAgger |" in text and "2 traj." in text and "transitions" in text
    experiment_report.plot(data, tmp_path / "experiment.png")
    assert (tmp_path / "experiment.png").stat().st_size > 10_000
    # Run again: everything is reused, nothing trained or evaluated again.
    again: list[str] = []
    assert run(config, tmp_path, say=again.append).cells == result.cells
    assert not any("training" in line or "evaluating" in line for line in again)
    with pytest.raises(ValueError, match="another configuration"):
        run(ExperimentConfig(task="pick", seeds=2, budgets=(2, 3)), tmp_path)
