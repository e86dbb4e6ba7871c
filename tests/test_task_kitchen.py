"""The kitchen task in real MuJoCo: seeded placements, the door spring, the subtask checks,
and the closed-loop expert (with and without a push)."""

from __future__ import annotations

import numpy as np
import pytest

from control.tasks.base import Split, set_free_body
from control.tasks.env import TaskEnv
from control.tasks.kitchen import KitchenTask


@pytest.fixture(scope="module")
def env() -> TaskEnv:
    return TaskEnv(KitchenTask())


def _set_joint(env: TaskEnv, name: str, value: float) -> None:
    joint = env.sim.model.joint(name)
    env.sim.data.qpos[joint.qposadr[0]] = value
    env.sim.data.qvel[joint.dofadr[0]] = 0.0
    env.sim.forward()


def _hold(env: TaskEnv, torso: float) -> np.ndarray:
    """An action keeping the arms where they are, with the gantry at ``torso``."""
    action = np.concatenate([env.observe().joint_position, np.zeros(3)])
    action[env.layout.index("torso_lift")] = torso
    return action


def _run_expert(env: TaskEnv, seed: int, split: Split, push_at: int | None = None
                ) -> tuple[bool, tuple[bool, ...], str | None, float]:
    """Success, subtasks, what was pushed, and how far the push moved the tomato 0.2 s on."""
    expert = env.task.expert(env.robot)
    obs = env.reset(seed, split)
    pushed, moved, before = None, 0.0, None
    while True:
        if env.steps == push_at:
            before = obs.objects["tomato_pose"][:3].copy()
            pushed = env.perturb(np.random.default_rng(2))
        if before is not None and push_at is not None and env.steps == push_at + 4:
            moved = float(np.linalg.norm(obs.objects["tomato_pose"][:3] - before))
        result = env.step(expert.act(obs))
        obs = result.observation
        if result.done:
            return result.success, result.subtasks, pushed, moved


def test_same_seed_same_placement(env: TaskEnv) -> None:
    first = env.reset(7, "train")
    episode = dict(env.episode)
    other = env.reset(8, "train")
    again = env.reset(7, "train")
    assert env.episode == episode
    np.testing.assert_array_equal(again.objects["tomato_pose"], first.objects["tomato_pose"])
    np.testing.assert_array_equal(again.objects["pot_position"], first.objects["pot_position"])
    assert not np.array_equal(other.objects["tomato_pose"], first.objects["tomato_pose"])


def test_train_and_test_placements_are_disjoint(env: TaskEnv) -> None:
    assert isinstance(env.task, KitchenTask)
    c = env.task.config
    placements: dict[Split, set[int]] = {"train": set(), "test": set()}
    for split, seen in placements.items():
        for seed in range(30):
            obs = env.reset(seed, split)
            burner = int(np.argmax(obs.objects["burner"]))
            seen.add(burner)
            # The pot stands on the burner the observation names.
            offset = obs.objects["pot_position"][:2] - np.asarray(c.burners[burner])
            assert np.abs(offset).max() <= c.pot_jitter + 1e-9
    assert placements["train"] == set(c.burners_train) and len(placements["train"]) > 1
    assert placements["test"] == set(c.burners_test)
    assert not placements["train"] & placements["test"]


def test_spring_closes_a_released_door(env: TaskEnv) -> None:
    env.reset(0, "train")
    # Gantry up first: both hands above the door's swing (the left one rests in its path).
    for torso in np.linspace(0.33, 0.60, 30):
        env.step(_hold(env, float(torso)))
    _set_joint(env, "door_hinge", 1.2)
    assert env.observe().objects["door_angle"][0] == pytest.approx(1.2)
    for _ in range(30):  # 1.5 s with nothing holding the door
        env.step(_hold(env, 0.60))
    angle = float(env.observe().objects["door_angle"][0])
    assert abs(angle) < 0.02  # shut, against its stop


def test_subtask_checks(env: TaskEnv) -> None:
    task = env.task
    assert isinstance(task, KitchenTask)
    c = task.config
    obs = env.reset(3, "train")
    sim = env.sim
    assert task.subtask_status(sim) == (False, False, False, False)

    _set_joint(env, "door_hinge", 1.2)
    assert task.subtask_status(sim)[0]

    # Out of the cabinet and up in the air (held), with the door open: picked.
    set_free_body(sim, "tomato", np.array([0.55, 0.05, 0.90]), 0.0)
    sim.forward()
    assert task.subtask_status(sim)[1]
    _set_joint(env, "door_hinge", 0.0)  # the door was not held open: not picked
    assert not task.subtask_status(sim)[1]

    pot = obs.objects["pot_position"]
    set_free_body(sim, "tomato", pot + np.array([0.0, 0.0, 0.10]), 0.0)
    sim.forward()
    assert not task.subtask_status(sim)[2]  # above the pot, not in it
    set_free_body(sim, "tomato", pot + np.array([0.0, 0.0, c.pot_wall + c.tomato_radius]), 0.0)
    sim.forward()
    assert task.subtask_status(sim)[2]

    burner = int(np.argmax(obs.objects["burner"]))
    other = (burner + 1) % len(c.dial_positions)
    _set_joint(env, f"dial{other}_hinge", 1.3)
    assert not task.subtask_status(sim)[3]  # the wrong stove's dial
    _set_joint(env, f"dial{burner}_hinge", 1.3)
    assert task.subtask_status(sim)[3]


@pytest.mark.parametrize(("split", "seed"), [("train", 0), ("train", 1), ("test", 0),
                                             ("test", 2)])
def test_expert_completes_every_subtask(env: TaskEnv, split: Split, seed: int) -> None:
    success, subtasks, _, _ = _run_expert(env, seed, split)
    assert subtasks == (True, True, True, True)
    assert success
    assert env.steps < env.task.max_steps


def test_expert_recovers_from_a_push(env: TaskEnv) -> None:
    # Door open, right hand on its way in: the tomato is knocked across the shelf.
    success, _, pushed, moved = _run_expert(env, 0, "train", push_at=55)
    assert pushed == "tomato"
    assert moved > 0.02
    assert success
