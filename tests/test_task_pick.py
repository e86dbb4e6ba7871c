"""The pick task: seeded placements, success test, and a closed-loop expert that recovers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.tasks.base import set_free_body
from control.tasks.env import TaskEnv
from control.tasks.motion import top_down
from control.tasks.pick import TASK_TYPES, PickTask, default_config


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(PickTask())


def _run_expert(env: TaskEnv, seed: int, split: str = "train", push_at: int = -1):
    expert = env.task.expert(env.robot)
    obs = env.reset(seed, split)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    while True:
        if env.steps == push_at:
            env.perturb(rng)
        result = env.step(expert.act(obs))
        obs = result.observation
        if result.done:
            return result


def test_reset_is_seeded_and_covers_the_four_task_types(env: TaskEnv) -> None:
    first = env.reset(11)
    again = env.reset(11)
    np.testing.assert_array_equal(first.objects["bar_pose"], again.objects["bar_pose"])
    np.testing.assert_array_equal(first.joint_position, again.joint_position)
    assert env.reset(12).objects["bar_pose"][1] != first.objects["bar_pose"][1]
    seen = set()
    for seed in range(40):
        env.reset(seed)
        seen.add(env.episode["task_type"])
    assert seen == set(TASK_TYPES)


def test_train_and_test_bin_placements_are_disjoint(env: TaskEnv) -> None:
    def bins(split: str) -> set[tuple[float, float]]:
        out = set()
        for seed in range(30):
            env.reset(seed, split)  # type: ignore[arg-type]
            out.add(tuple(round(v, 3) for v in env.sim.data.body("bin").xpos[:2]))
        return out

    train, test = bins("train"), bins("test")
    assert len(train) == len(default_config().bin_train)
    assert len(test) == len(default_config().bin_test)
    assert not train & test


def test_success_needs_the_bar_resting_in_the_bin_after_a_lift(env: TaskEnv) -> None:
    env.reset(3)
    assert env.task.subtask_status(env.sim) == (False, False)
    bar = "long_bar" if env.episode["task_type"] == "long_both" else "short_bar"
    bin_pos = env.sim.data.body("bin").xpos.copy()
    cfg = default_config()
    # Held above the bin: lifted, but not placed.
    set_free_body(env.sim, bar, bin_pos + np.array([0, 0, 0.2]), np.pi / 2)
    env.sim.forward()
    assert env.task.subtask_status(env.sim) == (True, False)
    # Lying on the bin's floor: placed.
    on_floor = cfg.bin_wall + cfg.bar_half_section + 1e-3
    set_free_body(env.sim, bar, bin_pos + np.array([0, 0, on_floor]), np.pi / 2)
    env.sim.forward()
    assert env.task.subtask_status(env.sim) == (False, True)
    # Teleported in without the lift: the env's in-order latch refuses the success.
    hold = np.concatenate([env.sim.follower.read().position, np.zeros(3)])
    result = env.step(hold)
    assert result.subtasks == (False, False) and not result.success


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_expert_places_every_task_type_on_train_and_held_out_bins(task_type: str) -> None:
    env = TaskEnv(PickTask(task_type=task_type))
    for split, seed in (("train", 0), ("test", 1)):
        result = _run_expert(env, seed, split)
        assert result.success, (task_type, split, result.subtasks)
        assert env.steps < env.task.max_steps


def test_expert_recovers_when_the_bar_is_knocked_out_of_its_hands() -> None:
    env = TaskEnv(PickTask(task_type="long_both"))
    expert = env.task.expert(env.robot)
    obs = env.reset(4)
    lifted_at = None
    while lifted_at is None:
        result = env.step(expert.act(obs))
        obs = result.observation
        if result.subtasks[0]:
            lifted_at = env.steps
    # Knock the bar back onto the table mid-carry: the hands must notice and regrasp.
    cfg = default_config()
    set_free_body(env.sim, "long_bar", np.array([0.50, 0.03, cfg.table_height + 0.03]), 1.8)
    obs = env.observe()
    while not result.done:
        result = env.step(expert.act(obs))
        obs = result.observation
    assert result.success
    assert env.steps > lifted_at + 20  # it really had to go back for the bar


def test_expert_survives_a_random_push(env: TaskEnv) -> None:
    result = _run_expert(env, 5, push_at=13)
    assert result.success


def test_bad_actions_are_refused_before_anything_moves(env: TaskEnv) -> None:
    env.reset(0)
    before = env.sim.data.qpos.copy()
    with pytest.raises(ValueError, match="values"):
        env.step(np.zeros(5))
    bad = np.zeros(env.layout.size)
    bad[2] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(bad)
    np.testing.assert_array_equal(env.sim.data.qpos, before)
    assert env.steps == 0


def test_low_dim_observation_layout(env: TaskEnv) -> None:
    obs = env.reset(0)
    # 17 joints + 3 base pose + bar pose 7 + length 1 + task type 4 + bin position 3
    assert obs.low_dim().shape == (17 + 3 + 7 + 1 + len(TASK_TYPES) + 3,)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
       st.sampled_from([None, "home"]), st.booleans())
def test_top_down_is_a_rotation_pointing_down_for_any_finger_axis(
        axis: list[float], reference: str | None, vertical: bool) -> None:
    """Every finger axis, a vertical one included (the y axis of a bar rolled onto its side,
    which made the expert's action NaN): a proper rotation, pointing straight down, its
    fingers closing along the axis' level direction where it has one."""
    finger = np.array([0.0, 0.0, 1.0]) if vertical else np.array(axis)
    ref = top_down(np.array([1.0, 0.0, 0.0])) if reference else None
    rot = top_down(finger, ref)
    assert np.all(np.isfinite(rot))
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot[:, 2], [0.0, 0.0, 1.0], atol=1e-9)
    level = np.array([finger[0], finger[1], 0.0])
    if np.linalg.norm(level) > 1e-6:
        assert abs(rot[:, 1] @ level) == pytest.approx(np.linalg.norm(level))
