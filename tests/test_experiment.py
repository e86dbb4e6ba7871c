"""`robocopilot experiment paper`: the reduction over seeds as pure arithmetic, and the whole
experiment end to end on a tiny network and short episodes (every method at every budget,
held-out evaluation, resumable, JSON + markdown + plot)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_learning_helpers import tiny

from learning.checkpoint import load_checkpoint
from learning.config import StepRule
from learning.dagger import Row, TeachConfig, TeachResult
from learning.experiment import ExperimentConfig, WallClock, aggregate, run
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
    first = WallClock(tmp_path / "exp", clock=lambda: now[0])
    now[0] += 30.0
    first.save()  # its last progress line
    now[0] += 5.0  # then it was stopped: these 5 s are not on record
    second = WallClock(tmp_path / "exp", clock=lambda: now[0])
    now[0] += 20.0
    assert second.save() == pytest.approx(50.0) and second.this_invocation() == 20.0
    assert WallClock(tmp_path / "exp").before == pytest.approx(50.0)
    assert [p.name for p in (tmp_path / "exp").iterdir()] == ["wall-seconds.json"]


def test_the_command_reports_each_seed_as_it_finishes(tmp_path: Path, monkeypatch) -> None:
    """A table of many hours: the seeds done so far are in table.md, results.json and the
    plot before the last one finishes. (The teach runs are stood in for: the end-to-end
    test below runs real ones.)"""
    import learning.experiment
    from robocopilot.cli import main

    seen: list[str] = []
    rules: list[StepRule | None] = []

    def fake_run(c, out, say, on_seed, work):
        rules.append(c.scratch_rule)
        results = [TeachResult(c.teach_config(seed), [_row("continual", 0, 10, 0.2 * (seed + 1)),
                                                      _row("continual", 1, 15, 0.5)])
                   for seed in range(c.seeds)]
        say("seed 1 trained")
        records = [{"seed": s, "machine": "a test machine", "wall_seconds": 600.0 * (s + 1)}
                   for s in range(2)]
        on_seed(0, results[0], records[0])
        seen.append((out / "table.md").read_text())
        on_seed(1, results[1], records[1])
        return learning.experiment.ExperimentResult(c, aggregate(results), results, 1.0,
                                                    ["a test machine"], records)

    monkeypatch.setattr(learning.experiment, "run", fake_run)
    out = tmp_path / "exp"
    assert main(["experiment", "paper", "--task", "pick", "--seeds", "2", "--budgets", "10,15",
                 "--out", str(out)]) == 0
    assert "over 1 of 2 seeds (in progress)" in seen[0] and "| Offline BC | 20% |" in seen[0]
    assert "- seed 0: a test machine, 10 min" in seen[0] and "seed 1:" not in seen[0]
    final = (out / "table.md").read_text()
    assert "- seed 1: a test machine, 20 min" in final
    assert "over 2 seed(s)" in final and "| Offline BC | 30% ± 10% |" in final
    assert json.loads((out / "results.json").read_text())["seeds_done"] == 2
    assert (out / "wall-seconds.json").is_file() and (out / "experiment.png").is_file()
    # --scratch-epochs: at least --steps, more where a set needs them for that many epochs.
    assert main(["experiment", "paper", "--task", "pick", "--seeds", "2", "--budgets", "10,15",
                 "--steps", "3000", "--scratch-epochs", "40", "--out", str(tmp_path / "e")]) == 0
    assert rules == [None, StepRule(epochs=40.0, least=3000, most=30_000)]
    assert rules[1] is not None and rules[1].steps(2_880, 64) == 3000  # pick's 40 demos
    assert rules[1].steps(9_827, 64) == 6_142  # transport's


def test_a_floor_step_rule_leaves_small_sets_alone() -> None:
    rule = StepRule.at_least(3000, 40.0)
    assert [rule.steps(w, 64) for w in (0, 720, 4_800, 4_801, 9_827, 10**7)] == \
        [3000, 3000, 3000, 3001, 6_142, 30_000]


def test_a_seed_on_record_is_not_run_again_even_where_its_work_folder_is_gone(
        tmp_path: Path, monkeypatch) -> None:
    """The results folder is kept (committed, copied to another machine) apart from the
    bulky episodes and checkpoints: a seed it records is done, wherever the rest went.
    (The teach runs are stood in for, counting the seeds that really ran.)"""
    import learning.experiment

    ran: list[int] = []

    def fake_teach(tc: TeachConfig, folder: Path, say) -> TeachResult:
        ran.append(tc.seed)
        folder.mkdir(parents=True, exist_ok=True)
        return TeachResult(tc, [replace(_row("continual", 0, 10, 0.2 * (tc.seed + 1)),
                                        checkpoint=str(folder / "continual-00.pt"))])

    monkeypatch.setattr(learning.experiment, "teach", fake_teach)
    c = ExperimentConfig(task="pick", seeds=2, budgets=(10, 15))
    results, work = tmp_path / "results", tmp_path / "scratch" / "work"
    first = run(c, results, say=lambda line: None, work=work)
    assert ran == [0, 1] and first.machines == [learning.experiment.machine()]
    record = (results / "seed-0.json").read_text()
    assert str(tmp_path) not in record  # no path of the machine it ran on
    assert json.loads(record)["rows"][0]["checkpoint"] == "seed-0/continual-00.pt"
    assert json.loads(record)["wall_seconds"] >= 0.0
    assert [s["seed"] for s in first.seeds] == [0, 1]
    assert [r.rows[0].checkpoint for r in first.runs] == [f"seed-{s}/continual-00.pt"
                                                          for s in (0, 1)]
    shutil.rmtree(tmp_path / "scratch")
    lines: list[str] = []
    again = run(replace(c, workers=1), results, say=lines.append, work=tmp_path / "elsewhere")
    assert ran == [0, 1] and again.cells == first.cells
    assert lines == [f"[seed {s + 1}/2] on record in {results / f'seed-{s}.json'}: not run "
                     "again" for s in (0, 1)]
    # A record made before a setting was added counts it as its default.
    older = json.loads((results / "seed-1.json").read_text())
    del older["config"]["doubt_samples"]
    (results / "seed-1.json").write_text(json.dumps(older))
    assert run(c, results, say=lambda line: None, work=work).cells == first.cells
    # One made before blend steps were told apart trained them as the person's: the
    # table's recipe (TABLE_BLEND_RULE), not the drop a new teach run defaults to.
    del older["config"]["train"]["blend_rule"]
    (results / "seed-1.json").write_text(json.dumps(older))
    assert run(c, results, say=lambda line: None, work=work).cells == first.cells
    with pytest.raises(ValueError, match="another configuration"):
        run(replace(c, train=replace(c.train, blend_rule="drop")), results, work=work)
    # A record that is not one, or is another experiment's, is refused, not rerun over.
    (results / "seed-1.json").write_text('{"rows": [')
    with pytest.raises(ValueError, match=r"seed-1\.json: not a seed's record"):
        run(c, results, work=work)
    other = json.loads(record)
    other["config"]["eval_episodes"] = 7
    (results / "seed-1.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another configuration; delete it"):
        run(c, results, work=work)
    assert ran == [0, 1]


@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, 500), st.integers(1, 5000), st.integers(0, 5000),
       st.integers(0, 200_000), st.integers(1, 512))
def test_a_step_rule_stays_in_its_bounds_and_grows_with_the_data(
        epochs: float, least: int, span: int, windows: int, batch: int) -> None:
    rule = StepRule(epochs, least, least + span)
    steps = rule.steps(windows, batch)
    assert least <= steps <= least + span
    assert rule.steps(windows + batch, batch) >= steps
    if least < steps < least + span:  # not clamped: that many passes over the windows
        passes = epochs * windows
        assert steps * batch >= passes * (1 - 1e-12) and (steps - 1) * batch < passes


def test_bad_step_rules_are_refused() -> None:
    for bad in ((0.0, 1, 2), (1.0, 0, 2), (1.0, 3, 2)):
        with pytest.raises(ValueError, match="step rule"):
            StepRule(*bad)
    with pytest.raises(ValueError, match="batch size"):
        StepRule(1.0, 1, 2).steps(10, 0)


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
                              train=tiny(steps=16), episode_seconds=2.5,
                              scratch_rule=StepRule(epochs=0.25, least=6, most=16),
                              finetune_rule=StepRule(epochs=0.1, least=3, most=5))
    lines: list[str] = []
    result = run(config, tmp_path, say=lines.append)
    cells = {(c.method, c.trajectories) for c in result.cells}
    assert cells == {(m, b) for m in ("offline", "continual", "batched") for b in (2, 3)}
    [seed] = result.runs
    rows = {(r.method, r.trajectories): r for r in seed.rows}
    # Batched DAgger: from scratch on the round's aggregate; Offline BC: demonstrations only.
    batched = load_checkpoint(tmp_path / rows[("batched", 3)].checkpoint).training
    assert batched["init_checkpoint"] is None
    assert len(batched["episode_ids"]) + len(batched["val_episode_ids"]) == 3
    assert rows[("offline", 3)].human_fraction == 1.0
    assert rows[("continual", 3)].human_fraction < 1.0
    # Each training's steps follow its rule, from the labelled windows of its set (the
    # person's steps: the rounds train on their labels alone).
    for (method, budget), row in rows.items():
        rule = config.finetune_rule if method == "continual" and budget > 2 else \
            config.scratch_rule
        assert rule is not None
        steps = load_checkpoint(tmp_path / row.checkpoint).training["steps"]
        assert steps == rule.steps(row.human_steps_total, config.train.batch_size)
    assert all(json.loads(p.read_text())["split"] == "test"
               for p in (tmp_path / "seed-0").glob("*.eval.json"))
    assert all(line.startswith("[seed 1/1] ") for line in lines)
    # The reports.
    data = experiment_report.write_report(tmp_path, result, result.wall_seconds)
    text = (tmp_path / "table.md").read_text()
    assert "| Continual DAgger |" in text and "2 traj." in text and "transitions" in text
    assert "over 1 seed(s)" in text
    assert json.loads((tmp_path / "results.json").read_text())["cells"] == data["cells"]
    assert (tmp_path / "experiment.png").stat().st_size > 10_000
    # While seeds are still running, the report says how many it stands on.
    partial = {**data, "config": {**data["config"], "seeds": 3}}
    assert "over 1 of 3 seeds (in progress)" in experiment_report.markdown(partial)
    # Run again: the seed is on record. Without the record, its teach run resumes: its
    # trainings and evaluations are reused, nothing trained or evaluated again.
    assert run(config, tmp_path, say=lambda line: None).cells == result.cells
    (tmp_path / "seed-0.json").unlink()
    again: list[str] = []
    assert run(config, tmp_path, say=again.append).cells == result.cells
    assert not any("training" in line or "evaluating" in line for line in again)
    with pytest.raises(ValueError, match="another configuration"):
        run(ExperimentConfig(task="pick", seeds=2, budgets=(2, 3)), tmp_path)


def test_baselines_trained_beside_the_chain_are_what_their_turns_would_have_made(
        tmp_path: Path) -> None:
    """--parallel 2 only changes when the baselines train: every row is the same as one
    training after another, every checkpoint too (to float rounding)."""

    config = ExperimentConfig(task="pick", seeds=1, budgets=(2, 3), eval_episodes=2,
                              train=tiny(steps=8), episode_seconds=2.5)
    alone = run(config, tmp_path / "in-turn", say=lambda line: None)
    lines: list[str] = []
    beside = run(replace(config, parallel=2), tmp_path / "beside", say=lines.append)
    assert any("trained beside the chain" in line for line in lines)
    assert beside.cells == alone.cells
    rows = {(r.method, r.trajectories): r for r in beside.runs[0].rows}
    for r in alone.runs[0].rows:
        other = rows[(r.method, r.trajectories)]
        assert (other.success, other.transitions, other.human_steps_total) == \
            (r.success, r.transitions, r.human_steps_total)
        a = load_checkpoint(tmp_path / "in-turn" / r.checkpoint)
        b = load_checkpoint(tmp_path / "beside" / other.checkpoint)
        # The same training; a process of its own may sum in another order (its thread
        # count), so the weights agree to float rounding, not always bit for bit.
        gap = max(float((a.state_dict[k].float() - b.state_dict[k].float()).abs().max())
                  for k in a.state_dict)
        assert gap < 1e-4, (r.method, r.trajectories, gap)
    # How fast is not what: the same experiment resumes whichever count it is given.
    assert run(config, tmp_path / "beside", say=lambda line: None).cells == beside.cells


def test_a_failed_chain_leaves_no_baseline_training_running_beside_it(
        tmp_path: Path, monkeypatch) -> None:
    """The chain fails (here its first training) while the baselines train beside it:
    teach raises, and no process of theirs outlives it (each would train for long)."""
    import multiprocessing

    import learning.dagger

    real = learning.dagger._train

    def failing(folders, config, out, *args, **kwargs):
        if out.name.startswith("continual"):
            raise RuntimeError("the chain's training failed")
        return real(folders, config, out, *args, **kwargs)

    monkeypatch.setattr(learning.dagger, "_train", failing)
    config = ExperimentConfig(task="pick", seeds=1, budgets=(2, 3), eval_episodes=2,
                              train=tiny(steps=100_000), episode_seconds=2.5, parallel=2)
    lines: list[str] = []
    with pytest.raises(RuntimeError, match="the chain's training failed"):
        run(config, tmp_path, say=lines.append)
    assert any("trained beside the chain" in line for line in lines)
    assert multiprocessing.active_children() == []
