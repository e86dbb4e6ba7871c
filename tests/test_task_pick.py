"""The pick task: seeded placements, success test, and a closed-loop expert that recovers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.robot.description import FOLLOWER_GRIPPER
from control.tasks.base import set_free_body
from control.tasks.env import TaskEnv
from control.tasks.motion import top_down
from control.tasks.pick import TASK_TYPES, PickTask, default_config, finger_room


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


def _expert_from(task_type: str, seed: int, pose: list[float],
                 bar_path: list[np.ndarray] | None = None):
    """The expert from home arms, with the bar where a policy left it (``pose``: position
    and quaternion, w x y z); the episode's reset seed places the bin. ``bar_path`` gets
    the bar's position at every step."""
    env = TaskEnv(PickTask(task_type=task_type))
    expert = env.task.expert(env.robot)
    env.reset(seed)
    bar = "long_bar" if task_type == "long_both" else "short_bar"
    set_free_body(env.sim, bar, np.array(pose[:3]), quat=np.array(pose[3:]))
    env.sim.forward()
    obs = env.observe()
    while True:
        result = env.step(expert.act(obs))
        obs = result.observation
        if bar_path is not None:
            bar_path.append(obs.objects["bar_pose"][:3].copy())
        if result.done:
            return result


# States a policy left in teach rounds, where the operator's expert used to get stuck.
def test_expert_grasps_a_bar_lying_beside_the_bin_without_landing_on_its_wall() -> None:
    # Its far edge 2.5 cm from the bin's near wall: fully opened fingers land on the rim.
    result = _expert_from("short_middle", 202019, [0.604, 0.11, 0.765, 0.739, 0, 0, 0.673])
    assert result.success, result.subtasks


def test_expert_slides_its_grasp_along_a_bar_whose_end_lies_by_the_bin() -> None:
    # A long bar on its side, its right end 4 cm from the wall: the right hand's grasp has
    # too little room there even for narrowly opened fingers.
    result = _expert_from("long_both", 202003,
                           [0.565, 0.087, 0.765, 0.439, 0.439, 0.554, 0.554])
    assert result.success, result.subtasks


def test_a_hand_that_holds_drags_the_bar_clear_for_the_hand_that_has_no_room() -> None:
    # Yawed so its left end lies 1.5 cm from the bin's wall and its right end 5 cm: the
    # right hand grasps, and drags the bar away until the left one's fingers fit.
    table = default_config().table_height
    yaw = np.pi / 2 - 0.2
    path: list[np.ndarray] = []
    result = _expert_from("short_middle", 202019,  # bin at (0.725, 0.1)
                          [0.605, 0.11, table + 0.015, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)],
                          path)
    assert result.success, result.subtasks
    on_table = [p for p in path if p[2] < table + 0.04]
    assert min(p[0] for p in on_table) < 0.605 - 0.01  # dragged toward the robot first


def test_expert_grasps_a_bar_rolled_onto_its_side_square_to_its_length() -> None:
    # Its own y axis points up: the fingers must still close across the bar, not along it.
    result = _expert_from("short_right", 101004,
                          [0.493, -0.098, 0.765, 0.638, -0.638, -0.305, 0.305])
    assert result.success, result.subtasks


def test_expert_places_again_a_bar_perched_on_the_bins_wall() -> None:
    # "In the bin" (its centre inside the walls, below the rim) but up on the end wall.
    result = _expert_from("short_left", 202000,
                           [0.715, 0.15, 0.814, 0.704, 0.255, 0.053, 0.661])
    assert result.success, result.subtasks
    assert all(result.subtasks)  # lifted off the wall, then put down on the floor


def test_finger_room_stops_at_the_bins_wall() -> None:
    c = default_config()
    half_width = FOLLOWER_GRIPPER.finger_width / 2
    bin_pos = np.array([0.725, 0.0, c.table_height])
    near_face = bin_pos[0] - c.bin_inner_half[0] - c.bin_wall
    along_y = np.array([0.0, 1.0, 0.0])
    across_x = np.array([1.0, 0.0, 0.0])

    def room(x: float, y: float = 0.0) -> float:
        return finger_room(np.array([x, y, 0.76]), across_x, along_y, bin_pos, c, half_width)

    assert 0.022 <= room(near_face - 0.025) <= 0.026
    # Inside the bin, the walls bound it from within; far from it, nothing does.
    inner_face = bin_pos[0] - c.bin_inner_half[0]
    assert room(inner_face + 0.03) == pytest.approx(0.03, abs=0.003)
    assert room(0.45) == pytest.approx(0.07, abs=0.002)
    # A finger's width reaches the wall's corner from beside the bin's end.
    end = bin_pos[1] + c.bin_inner_half[1] + c.bin_wall
    assert room(near_face - 0.025, end + 0.008) < 0.03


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
