"""The `transport` task in real MuJoCo: seeded placements, subtask checks, and its closed-loop
expert carrying the beam to the tote, also after a push and after losing the beam."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.tasks.base import Expert, Split, set_free_body, yaw_of
from control.tasks.env import StepResult, TaskEnv
from control.tasks.transport import TransportConfig, TransportTask, default_config

SPLITS: tuple[Split, Split] = ("train", "test")


@pytest.fixture(scope="module")
def config() -> TransportConfig:
    return default_config()


@pytest.fixture(scope="module")
def env(config: TransportConfig) -> TaskEnv:
    return TaskEnv(TransportTask(config))


def _hold(env: TaskEnv) -> np.ndarray:
    """An action that keeps the robot where it is and the base still."""
    return np.concatenate([env.sim.follower.read().position, np.zeros(3)])


def _run(env: TaskEnv, expert: Expert, until: int | None = None) -> StepResult:
    """Step the expert to the end of the episode, or up to step ``until``."""
    obs = env.observe()
    while True:
        result = env.step(expert.act(obs))
        obs = result.observation
        if result.done or env.steps == until:
            return result


def _tote_direction(episode: dict[str, object]) -> float:
    direction = episode["tote_direction_deg"]
    assert isinstance(direction, float)
    return direction


def test_same_seed_same_placement(env: TaskEnv) -> None:
    first = env.reset(7, "train")
    episode = dict(env.episode)
    again = env.reset(7, "train")
    assert env.episode == episode
    for key in ("beam_pose", "tote_pose"):
        np.testing.assert_array_equal(first.objects[key], again.objects[key])
    other = env.reset(8, "train")
    assert not np.allclose(other.objects["tote_pose"], first.objects["tote_pose"])


def test_train_and_test_tote_placements_are_disjoint(env: TaskEnv,
                                                     config: TransportConfig) -> None:
    c = config
    directions: dict[Split, list[float]] = {"train": [], "test": []}
    for split in SPLITS:
        for seed in range(60):
            obs = env.reset(seed, split)
            directions[split].append(_tote_direction(env.episode))
            distance = float(np.linalg.norm(obs.objects["tote_pose"][:2]))
            assert c.tote_distance[0] <= distance <= c.tote_distance[1]
    # Every sector of each split is used, and no test direction comes near a train one.
    for split, centres in zip(SPLITS, (c.train_directions, c.test_directions), strict=True):
        assert {_nearest(centres, d) for d in directions[split]} == set(centres)
    gap = min(_angle_between(a, b) for a in directions["train"] for b in directions["test"])
    assert gap > 5.0


def _angle_between(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _nearest(centres: tuple[float, ...], direction: float) -> float:
    return min(centres, key=lambda centre: _angle_between(centre, direction))


def test_tote_is_away_and_needs_a_turn(env: TaskEnv) -> None:
    """Over the test sectors the tote stands sideways or behind: the base must turn."""
    turns = []
    for seed in range(12):
        obs = env.reset(seed, "test")
        tote = obs.objects["tote_pose"]
        turns.append(abs(math.atan2(tote[1], tote[0])))
    assert max(turns) > math.radians(120)


@pytest.mark.parametrize("split", ["train", "test"])
def test_subtasks_false_at_reset(env: TaskEnv, split: Split) -> None:
    for seed in range(3):
        env.reset(seed, split)
        assert env.task.subtask_status(env.sim) == (False, False, False)


def test_subtasks_follow_the_beam_into_the_tote(env: TaskEnv, config: TransportConfig) -> None:
    obs = env.reset(3, "train")
    tote = obs.objects["tote_pose"]
    across_tote = yaw_of(tote[3:]) + np.pi / 2  # along the tote's long axis
    c = config
    # Lifted but still beside the tote: only "lift".
    beside = tote[:3] + np.array([0.0, 0.0, 0.4]) + 0.8 * np.array(
        [math.cos(across_tote), math.sin(across_tote), 0.0])
    set_free_body(env.sim, "beam", beside, across_tote)
    env.sim.forward()
    assert env.task.subtask_status(env.sim) == (True, False, False)
    # Above the tote, not yet down in it.
    above = tote[:3] + np.array([0.0, 0.0, c.tote_height + 0.2])
    set_free_body(env.sim, "beam", above, across_tote)
    env.sim.forward()
    assert env.task.subtask_status(env.sim) == (True, True, False)
    # The env latches them in order as the beam goes up, over and into the tote.
    assert env.step(_hold(env)).subtasks == (True, True, False)
    floor = tote[:3] + np.array([0.0, 0.0, c.tote_wall + c.beam_half_section + 1e-3])
    set_free_body(env.sim, "beam", floor, across_tote)
    result = env.step(_hold(env))
    assert env.task.subtask_status(env.sim) == (False, True, True)
    assert result.subtasks == (True, True, True)
    assert result.success and result.done


def test_beam_in_tote_without_lift_does_not_count(env: TaskEnv,
                                                  config: TransportConfig) -> None:
    """CALVIN rule: the drop only counts after the lift."""
    obs = env.reset(4, "test")
    tote = obs.objects["tote_pose"]
    c = config
    floor = tote[:3] + np.array([0.0, 0.0, c.tote_wall + c.beam_half_section + 1e-3])
    set_free_body(env.sim, "beam", floor, yaw_of(tote[3:]) + np.pi / 2)
    result = env.step(_hold(env))
    assert env.task.subtask_status(env.sim) == (False, True, True)
    assert result.subtasks == (False, False, False)
    assert not result.success


@pytest.mark.parametrize(("split", "seed"), [("train", 0), ("train", 1), ("test", 0),
                                             ("test", 3)])
def test_expert_carries_the_beam_into_the_tote(env: TaskEnv, split: Split, seed: int) -> None:
    obs = env.reset(seed, split)
    start_tote = obs.objects["tote_pose"].copy()
    result = _run(env, env.task.expert(env.robot))
    assert result.success, env.episode
    assert result.subtasks == (True, True, True)
    end = result.observation
    # It drove over to the tote rather than reaching it from the start.
    assert np.linalg.norm(end.base_pose[:2]) > 0.6
    np.testing.assert_allclose(end.objects["tote_pose"], start_tote)
    assert env.steps < env.task.max_steps // 2


@pytest.mark.parametrize(("seed", "push_seed", "push_at", "pushed"),
                         [(5, 11, 70, "beam"), (1, 4, 25, "right_arm")])
def test_expert_recovers_from_a_perturbation(env: TaskEnv, seed: int, push_seed: int,
                                              push_at: int, pushed: str) -> None:
    """The beam kicked while carried, an arm kicked while reaching for the grasp."""
    env.reset(seed, "train")
    expert = env.task.expert(env.robot)
    _run(env, expert, until=push_at)
    assert env.perturb(np.random.default_rng(push_seed)) == pushed
    result = _run(env, expert)
    assert result.success


def test_expert_fetches_the_beam_again_after_losing_it(env: TaskEnv) -> None:
    """Knock the beam out of the hands mid-drive, onto the floor away from the tote: the
    expert must drive to it, grasp it again and still deliver it (a fresh expert takes over,
    so nothing carries over from before the loss)."""
    obs = env.reset(2, "train")
    result = _run(env, env.task.expert(env.robot), until=80)
    obs = result.observation
    assert result.subtasks[0] and not result.subtasks[1]
    x, y, _yaw = obs.base_pose
    away = math.atan2(y - obs.objects["tote_pose"][1], x - obs.objects["tote_pose"][0])
    dropped = np.array([x + math.cos(away + 0.6), y + math.sin(away + 0.6), 0.016])
    set_free_body(env.sim, "beam", dropped, 0.4)
    env.sim.forward()
    assert env.task.subtask_status(env.sim) == (False, False, False)
    expert = env.task.expert(env.robot)
    relifted = False
    obs = env.observe()
    while True:
        result = env.step(expert.act(obs))
        obs = result.observation
        relifted = relifted or env.task.subtask_status(env.sim)[0]
        if result.done:
            break
    assert relifted
    assert result.success
