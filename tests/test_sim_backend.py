"""The simulation backend behaves like the motors: MIT commands, torque estimates, limits."""

from __future__ import annotations

import time

import numpy as np
import pytest

from control.core.devices import MotorCommand
from control.robot import models
from control.robot.dynamics import RobotModel
from control.sim import world
from control.sim.backend import RealtimePacer, SimBackend

FOLLOWER, LEADER = models.follower(), models.leader()


@pytest.fixture(scope="module")
def worlds():
    return world.follower_world(FOLLOWER), world.leader_world(LEADER)


def _backend(worlds, realtime: bool = False) -> SimBackend:
    follower_model, leader_model = worlds
    return SimBackend(FOLLOWER, follower_model, LEADER, leader_model, realtime=realtime)


def _pose(names) -> np.ndarray:
    q = np.zeros(len(names))
    for i, n in enumerate(names):
        if n.endswith("shoulder_pitch"):
            q[i] = -0.7
        elif n.endswith("elbow"):
            q[i] = -1.1
        elif n == "torso_lift":
            q[i] = 0.3
        elif n.endswith("gripper"):
            q[i] = 0.02  # half open: off the joint limit
    return q


def _gains(names) -> tuple[np.ndarray, np.ndarray]:
    kp = np.array([3000.0 if n == "torso_lift" else 200.0 if "gripper" in n else 80.0
                   for n in names])
    kd = np.array([600.0 if n == "torso_lift" else 10.0 if "gripper" in n else 2.0
                   for n in names])
    return kp, kd


def test_pd_with_gravity_feed_forward_holds_a_pose(worlds) -> None:
    sim = _backend(worlds)
    names = sim.follower.joint_names
    q0 = _pose(names)
    sim.set_joint_positions(dict(zip(names, q0, strict=True)))
    dyn = RobotModel(FOLLOWER, names)
    kp, kd = _gains(names)
    for _ in range(1000):
        state = sim.follower.read()
        sim.follower.write(MotorCommand.pd(q0, kp, kd, dyn.gravity(state.position)))
        sim.step()
    state = sim.follower.read()
    assert np.abs(state.position - q0).max() < 2e-3
    assert np.abs(state.velocity).max() < 1e-2
    # At rest the motors deliver the gravity torque, and report it as their estimate.
    np.testing.assert_allclose(state.torque, dyn.gravity(state.position), atol=0.05)
    assert state.stamp == pytest.approx(1000 * sim.timestep)


def test_motor_torque_follows_the_mit_law_and_is_clamped(worlds) -> None:
    sim = _backend(worlds)
    names = sim.follower.joint_names
    n = len(names)
    rng = np.random.default_rng(1)
    target = rng.uniform(-0.2, 0.2, n)
    kp, kd = np.full(n, 30.0), np.full(n, 1.5)
    vel, ff = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    sim.follower.write(MotorCommand(target, vel, kp, kd, ff))
    before = sim.follower.read()
    sim.step()
    expected = kp * (target - before.position) + kd * (vel - before.velocity) + ff
    limits = np.array([FOLLOWER.joint_limits()[n].effort for n in names])
    np.testing.assert_allclose(sim.follower.read().torque, np.clip(expected, -limits, limits),
                               rtol=1e-6, atol=1e-6)
    # A far target saturates every motor at its rating.
    sim.follower.write(MotorCommand.pd(before.position + 10.0, np.full(n, 500.0), np.zeros(n)))
    sim.step()
    np.testing.assert_allclose(np.abs(sim.follower.read().torque), limits)


def test_bad_commands_are_refused_and_change_nothing(worlds) -> None:
    sim = _backend(worlds)
    n = len(sim.follower.joint_names)
    sim.follower.write(MotorCommand.pd(np.zeros(n), np.full(n, 10.0), np.full(n, 1.0)))
    gains = sim.model.actuator_gainprm[:, 0].copy()
    bad = np.zeros(n)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sim.follower.write(MotorCommand.pd(bad, np.full(n, 10.0), np.ones(n)))
    with pytest.raises(ValueError, match="non-negative"):
        sim.follower.write(MotorCommand.pd(np.zeros(n), np.full(n, -1.0), np.ones(n)))
    with pytest.raises(ValueError, match="joints"):
        sim.follower.write(MotorCommand.pd(np.zeros(n - 1), 1.0, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        sim.base.write(float("inf"), 0.0, 0.0)
    np.testing.assert_array_equal(sim.model.actuator_gainprm[:, 0], gains)


def test_simulation_is_deterministic(worlds) -> None:
    def run() -> np.ndarray:
        sim = _backend(worlds)
        names = sim.follower.joint_names
        kp, kd = _gains(names)
        rng = np.random.default_rng(5)
        for _ in range(300):
            sim.follower.write(MotorCommand.pd(rng.uniform(-0.5, 0.5, len(names)), kp, kd))
            sim.base.write(0.5, -0.2, 0.3)
            sim.step()
        return np.concatenate([sim.data.qpos, sim.data.qvel])

    np.testing.assert_array_equal(run(), run())


def test_base_tracks_body_frame_velocity_and_caps_speed(worlds) -> None:
    sim = _backend(worlds)
    sim.set_joint_positions({"base_yaw": np.pi / 2})
    sim.base.write(0.4, 0.1, 0.0)
    sim.step(500)
    state = sim.base.read()
    np.testing.assert_allclose(state.velocity, [0.4, 0.1, 0.0], atol=0.02)
    # Facing +y, forward motion is world +y.
    assert state.pose[1] > 0.3 and abs(state.pose[0]) < 0.2
    sim.base.write(3.0, 3.0, 0.0)
    sim.step(1000)
    assert np.hypot(*sim.base.read().velocity[:2]) == pytest.approx(sim.base.max_speed, rel=0.03)


def test_leader_floats_under_gravity_compensation(worlds) -> None:
    sim = _backend(worlds)
    assert sim.leader is not None
    names = sim.leader.joint_names
    q0 = _pose(names)
    sim.set_leader_positions(dict(zip(names, q0, strict=True)))
    dyn = RobotModel(LEADER, names)
    for _ in range(500):  # one second with torque = g(q) only: the arm must not fall
        sim.leader.write(MotorCommand.torques(dyn.gravity(sim.leader.read().position)))
        sim.step()
    assert np.abs(sim.leader.read().position - q0).max() < 0.01
    # Without compensation the same arm falls.
    sim.set_leader_positions(dict(zip(names, q0, strict=True)))
    sim.leader.write(MotorCommand.torques(np.zeros(len(names))))
    sim.step(500)
    assert np.abs(sim.leader.read().position - q0).max() > 0.3


@pytest.mark.parametrize("size", [(96, 96), (480, 640)])
def test_wrist_cameras_render_at_the_requested_size(worlds, size) -> None:
    sim = _backend(worlds)
    sim.forward()
    frames = [sim.render(cam.name, *size) for cam in FOLLOWER.cameras]
    for frame in frames:
        assert frame.shape == (*size, 3) and frame.dtype == np.uint8
        assert frame.std() > 1.0  # a scene, not a blank buffer
    sim.close()


def test_realtime_pacing_ties_sim_time_to_the_wall_clock() -> None:
    pacer = RealtimePacer()
    start = time.perf_counter()
    for k in range(0, 11):
        pacer(k * 0.02)
    assert time.perf_counter() - start >= 0.19
