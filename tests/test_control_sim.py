"""The control process on the MuJoCo backend: force feedback, take-over, faults, safety."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from contract.episode import Segment
from control.core.controller import ControlCore, ControllerConfig
from control.core.devices import JointState, MotorCommand
from control.core.modes import Mode
from control.operators.inputs import Button, InputBus
from control.operators.simulated import HAND_KD, HAND_KP
from control.policy.runner import PolicyRunner, ProposalStatus, RunnerConfig
from control.policy.scripted import ExpertPolicy
from control.sim.backend import SimJointDevice
from control.tasks.env import TaskEnv
from control.tasks.pick import PickTask


class Rig:
    """A pick scene with the leader, a control core, and a stand-in for the person's hand."""

    def __init__(self, policy=None, runner_config: RunnerConfig | None = None,
                 config: ControllerConfig | None = None, seed: int = 0) -> None:
        self.env = TaskEnv(PickTask(task_type="long_both"), with_leader=True)
        self.env.reset(seed)
        self.sim = self.env.sim
        assert self.sim.leader is not None and self.sim.leader_robot is not None
        arm = [self.env.layout.index(n) for n in self.sim.leader.joint_names]
        q = self.sim.follower.read().position[arm]
        self.sim.set_leader_positions(dict(zip(self.sim.leader.joint_names, q, strict=True)))
        self.sim.forward()
        self.bus = InputBus()
        self.runner = None
        if policy is not None:
            lower, upper = self.env.joint_limits
            self.runner = PolicyRunner(policy, self.env.layout.size, lower, upper,
                                       runner_config or RunnerConfig(replan_every=1))
            self.runner.start()
        self.follower_device = self.sim.follower
        self.core = ControlCore(self.env.robot, self.sim.leader_robot, self.sim.follower,
                                self.sim.leader, self.sim.base, self.bus, self.runner,
                                lambda: self.env.task.objects(self.sim), config)
        self.hand: np.ndarray | None = None  # leader pose the person's hand holds, if any
        self.hand_stiffness = 1.0  # times a relaxed hand (HAND_KP)
        self.hand_torque = np.zeros(14)  # a push or pull on top
        self.actions: list[np.ndarray] = []
        self.leader_velocity: list[float] = []
        self.modes: list[Mode] = []
        self.statuses: list[str | None] = []  # the runner's, each cycle

    def leader_q(self) -> np.ndarray:
        assert self.sim.leader is not None
        return self.sim.leader.read().position

    def run(self, seconds: float) -> None:
        hand, leader = self.sim.hand, self.sim.leader
        assert hand is not None and leader is not None
        kp = np.tile(HAND_KP, 2) * self.hand_stiffness
        kd = np.tile(HAND_KD, 2) * self.hand_stiffness
        for _ in range(round(seconds / self.sim.timestep)):
            self.core.cycle(self.sim.time)
            if self.hand is None:
                hand.write(MotorCommand.torques(self.hand_torque))
            else:
                hand.write(MotorCommand.pd(self.hand, kp, kd, self.hand_torque))
            self.sim.step(1)
            self.actions.append(self.core.last_action.copy())
            self.leader_velocity.append(float(np.abs(leader.read().velocity).max()))
            self.modes.append(self.core.mode)
            self.statuses.append(self.runner.status if self.runner is not None else None)

    def press(self, button: Button) -> None:
        self.bus.press(button, "test")

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()


def _expert_policy(rig_task: PickTask | None = None) -> ExpertPolicy:
    from control.robot import models

    return ExpertPolicy(rig_task or PickTask(task_type="long_both"), models.follower())


@pytest.mark.parametrize("alpha", [0.2, 0.5])
def test_contact_force_on_the_follower_is_felt_at_alpha_on_the_leader(alpha: float) -> None:
    rig = Rig(config=ControllerConfig(alpha=0.3, beta=0.3))
    rig.core.set_feedback(alpha, 0.3)  # changed at run time
    rig.press(Button.START)
    rig.run(0.02)
    assert rig.core.mode is Mode.TELEOP
    rig.hand = rig.leader_q()  # the person holds the handle still, firmly
    rig.hand_stiffness = 8.0
    palm = rig.sim.model.body("left_gripper_base").id
    rig.sim.data.xfrc_applied[palm, :3] = [0.0, 15.0, -25.0]  # the hand hits something
    rig.run(1.5)
    core, env = rig.core, rig.env
    f = rig.sim.follower.read()
    lead = rig.sim.leader.read()  # type: ignore[union-attr]
    g_f = core.follower_model.gravity(f.position)[core._arm]
    g_l = core.leader_arm.model.gravity(lead.position)
    felt_by_follower = f.torque[core._arm] - g_f
    felt_by_leader = lead.torque - g_l
    left = [i for i, n in enumerate(core.arm_names) if n.startswith("left_")]
    # The follower resists the contact; its main joints carry several N·m.
    assert np.abs(felt_by_follower[left]).max() > 2.0
    strong = [i for i in left if abs(felt_by_follower[i]) > 0.5]
    np.testing.assert_allclose(felt_by_leader[strong], -alpha * felt_by_follower[strong],
                               rtol=0.1, atol=0.05)
    assert env.layout.size == 20


@pytest.mark.parametrize("switch_at", [0.31, 0.77, 1.23])
def test_take_over_and_release_are_bumpless(switch_at: float) -> None:
    rig = Rig(policy=_expert_policy())
    rig.press(Button.START)
    rig.run(switch_at)
    assert rig.core.mode is Mode.POLICY
    before = len(rig.actions)
    rig.press(Button.TAKE_OVER)
    rig.run(0.002)
    rig.hand = rig.leader_q()  # grabs the handle where it is and holds it
    rig.run(0.4)
    assert rig.modes[before] is Mode.TELEOP  # the switch took effect in that cycle
    arm = rig.core._arm
    acts = np.array(rig.actions)[:, arm]
    steps = np.abs(np.diff(acts, axis=0)).max(axis=1)
    normal = steps[before - 100:before - 1].max()
    assert steps[before - 1:before + 60].max() <= normal + 2e-3  # no jump at the switch
    # The leader never snaps: no faster through the switch than it was tracking before it.
    assert max(rig.leader_velocity[before:before + 100]) <= max(
        rig.leader_velocity[before - 100:before]) + 0.2
    # Release: the policy resumes from the current state, with a fresh chunk.
    released = rig.sim.time
    rig.hand = None
    rig.press(Button.RELEASE)
    rig.run(0.2)
    assert rig.core.mode is Mode.POLICY
    assert rig.runner is not None and rig.runner.current_chunk() is not None
    assert rig.runner.current_chunk().t0 >= released - 1e-9
    acts = np.array(rig.actions)[:, arm]
    k = len(acts) - 100
    steps = np.abs(np.diff(acts[k - 50:k + 10], axis=0)).max(axis=1)
    assert steps.max() < 0.05
    rig.close()


def test_grabbing_the_leader_takes_over_without_false_alarms() -> None:
    rig = Rig(policy=_expert_policy())
    rig.press(Button.START)
    rig.run(2.0)  # the policy moves the arms: the stiff leader follows without alarm
    assert set(rig.modes[10:]) == {Mode.POLICY}
    torque = np.zeros(14)
    torque[rig.core.arm_names.index("right_shoulder_pitch")] = 6.0
    rig.hand_torque = torque  # a person pulls on the handle
    start = len(rig.modes)
    rig.run(0.1)
    switched = rig.modes.index(Mode.TELEOP, start) - start
    assert switched * rig.sim.timestep <= 0.02
    assert any(a.kind == "take_over" and "grabbed" in a.message for a in rig.core.alerts)
    rig.close()


class _BadPolicy:
    obs_horizon = 1
    action_dt = 0.05

    def __init__(self, kind: str, good: ExpertPolicy) -> None:
        self.kind, self.good, self.calls = kind, good, 0
        self.release = threading.Event()  # a late policy's chunk comes once this is set

    def infer(self, history):
        self.calls += 1
        chunk = self.good.infer(history)
        if self.calls < 10:
            return chunk
        if self.kind == "nan":
            chunk[:, 3] = np.nan
        elif self.kind == "limits":
            chunk[:, 0] = 10.0
        elif self.kind == "raises":
            raise RuntimeError("CUDA out of memory")
        elif self.kind == "late":
            # Late whatever the machine's speed: a chunk that took 0.4 s of wall clock was
            # on time on a loaded machine, whose simulation ran slower than the clock.
            self.release.wait(timeout=60)
        return chunk


@pytest.mark.parametrize("kind", ["nan", "limits", "raises", "late"])
def test_a_broken_policy_makes_the_robot_hold_and_alerts(kind: str) -> None:
    policy = _BadPolicy(kind, _expert_policy())
    lockstep = kind != "late"
    rig = Rig(policy=policy, runner_config=RunnerConfig(replan_every=1, lockstep=lockstep))
    rig.press(Button.START)
    if lockstep:
        rig.run(1.0)
    else:
        for _ in range(40):  # wall-clock paced so the worker thread's slowness shows
            rig.run(0.05)
            time.sleep(0.05)
    assert rig.core.mode is Mode.POLICY  # a bad policy is not a fault of the robot
    fallbacks = [a for a in rig.core.alerts if a.kind == "policy_fallback"]
    assert fallbacks, rig.core.alerts
    acts = np.array(rig.actions)
    assert np.all(np.isfinite(acts))
    assert np.all(np.abs(acts[:, 0]) < 3.2)
    assert rig.statuses[-1] == (ProposalStatus.LATE if kind == "late"
                                else ProposalStatus.INVALID)
    tail = acts[-30:, :17]
    assert np.abs(tail - tail[-1]).max() < 1e-9  # holding position
    policy.release.set()
    rig.close()


class _FrozenAfter(SimJointDevice):
    """A device whose replies stop (stale readings) after ``t``."""

    def __init__(self, inner: SimJointDevice, t: float) -> None:
        self.__dict__.update(inner.__dict__)
        self._freeze_at = t
        self._frozen: JointState | None = None

    def read(self) -> JointState:
        state = super().read()
        if state.stamp >= self._freeze_at:
            if self._frozen is None:
                self._frozen = state
            return self._frozen
        return state


def test_missed_replies_move_to_safe_within_one_period() -> None:
    rig = Rig(policy=_expert_policy())
    frozen = _FrozenAfter(rig.sim.follower, 0.5)
    rig.core.devices.follower = frozen
    rig.press(Button.START)
    rig.run(0.5)
    assert rig.core.mode is Mode.POLICY
    start = len(rig.modes)
    rig.run(0.3)
    first_safe = rig.modes.index(Mode.SAFE, start) - start
    assert first_safe <= 2  # a missed reply, then SAFE on the next period
    assert any(f.kind == "watchdog" for f in rig.core.faults)
    # Damping, never limp: kp = 0, kd > 0 on every follower motor.
    acts = rig.sim.follower._act
    assert np.all(rig.sim.model.actuator_gainprm[acts, 0] == 0.0)
    assert np.all(rig.sim.model.actuator_biasprm[acts, 2] < 0.0)
    rig.close()


def _shoulder_speed(rig: Rig) -> float:
    dof = rig.sim.model.joint("left_shoulder_pitch").dofadr[0]
    return abs(float(rig.sim.data.qvel[dof]))


def test_safe_holds_the_arm_up_and_is_slower_than_limp() -> None:
    rig = Rig()
    rig.press(Button.START)
    rig.run(0.1)
    rig.press(Button.ESTOP)
    rig.run(0.4)
    assert rig.core.mode is Mode.SAFE
    safe = _shoulder_speed(rig)
    limp = Rig()  # the same arm with its motors off
    for _ in range(250):
        limp.sim.follower.write(MotorCommand.torques(np.zeros(17)))
        limp.sim.step(1)
    assert safe < 0.05  # e-stop with healthy readings: damping + gravity compensation
    assert _shoulder_speed(limp) > 10 * safe


def test_e_stop_wins_and_start_needs_a_reset() -> None:
    rig = Rig(policy=_expert_policy())
    rig.press(Button.START)
    rig.run(0.2)
    rig.press(Button.ESTOP)
    rig.run(0.002)
    assert rig.core.mode is Mode.SAFE
    rig.press(Button.START)
    rig.run(0.02)
    assert rig.core.mode is Mode.SAFE
    rig.press(Button.RESET)
    rig.press(Button.START)
    rig.run(0.02)
    assert rig.core.mode is Mode.POLICY
    rig.close()


def test_safe_start_refuses_far_apart_and_ramps_when_close() -> None:
    rig = Rig()
    lm = rig.sim.leader_model
    assert lm is not None and rig.sim.leader is not None
    names = rig.sim.leader.joint_names
    q = rig.sim.leader.read().position
    far = q.copy()
    far[names.index("left_elbow")] += 1.0
    rig.sim.set_leader_positions(dict(zip(names, far, strict=True)))
    rig.press(Button.START)
    rig.run(0.01)
    assert rig.core.mode is Mode.IDLE
    assert any(a.kind == "refused" for a in rig.core.alerts)
    near = q.copy()
    near[names.index("left_elbow")] += 0.3
    rig.sim.set_leader_positions(dict(zip(names, near, strict=True)))
    follower_before = rig.sim.follower.read().position.copy()
    rig.press(Button.START)
    rig.run(0.01)
    assert rig.core.mode is Mode.TELEOP and rig.core.leader_arm.aligning
    cycles = 0
    while rig.core.leader_arm.aligning and cycles < 1000:
        rig.run(0.002)
        cycles += 1
    # 0.3 rad at the 0.5 rad/s alignment speed: about 0.6 s, not a snap and not forever.
    assert 0.5 < cycles * rig.sim.timestep < 0.8
    lead = rig.sim.leader.read().position
    follower = rig.sim.follower.read().position
    assert np.abs(lead - follower[rig.core._arm]).max() < 0.02
    # The follower held still while the leader came to it.
    assert np.abs(follower - follower_before).max() < 0.01
    rig.close()


def test_follower_commands_respect_joint_limits_and_rated_speed() -> None:
    rig = Rig()
    rig.press(Button.START)
    rig.run(0.01)
    start = rig.leader_q()
    goal = start.copy()
    goal[rig.core.arm_names.index("left_elbow")] = 0.04  # against the elbow's stop at 0
    for w in np.linspace(0.0, 1.0, 40):  # the person swings the forearm out in 2 s
        rig.hand = (1 - w) * start + w * goal
        rig.run(0.05)
    rig.run(0.5)
    assert rig.core.mode is Mode.TELEOP
    acts = np.array(rig.actions)
    elbow = rig.core.layout.index("left_elbow")
    assert acts[:, elbow].max() > -0.05  # the person really pushed it to the stop
    assert acts[:, elbow].max() <= 0.0 + 1e-12
    rated = rig.core._rated_velocity
    steps = np.abs(np.diff(acts[:, :17], axis=0))
    assert np.all(steps <= rated * rig.sim.timestep + 1e-12)


def _segments(rig: Rig) -> list[tuple[float, Segment]]:
    records: list[tuple[float, Segment]] = []
    rig.core.policy_rate.on_step = lambda r: records.append((r.t, r.segment))
    return records


def test_a_take_over_recovers_until_the_operator_marks_the_correction() -> None:
    rig = Rig(policy=_expert_policy(), config=ControllerConfig(retreat=None))
    records = _segments(rig)
    rig.press(Button.START)
    rig.run(0.5)
    rig.press(Button.MARK_CORRECTION)  # nothing to mark while the policy drives
    rig.run(0.1)
    rig.press(Button.TAKE_OVER)
    rig.run(0.002)
    rig.hand = rig.leader_q()
    rig.run(2.0)  # however long: without a retreat rule only the mark ends the recovery
    marked = rig.sim.time
    rig.press(Button.MARK_CORRECTION)
    rig.run(0.3)
    rig.press(Button.MARK_CORRECTION)  # once per take-over
    rig.run(0.1)
    rig.hand = None
    rig.press(Button.RELEASE)
    rig.run(0.3)
    kinds = [(a.kind, a.message) for a in rig.core.alerts if a.kind in ("correction", "refused")]
    assert kinds == [("refused", "mark: no take-over is recovering"),
                     ("correction", "recovery over (marked)"),
                     ("refused", "mark: no take-over is recovering")]
    taken = next(t for t, s in records if s is not Segment.NONE)
    assert all(s is Segment.RECOVERY for t, s in records if taken <= t < marked)
    assert {s for t, s in records if marked + 0.05 < t < marked + 0.3} == {Segment.CORRECTION}
    assert records[-1][1] is Segment.NONE  # handed back
    rig.close()


@pytest.mark.parametrize("retreat", [True, False])
def test_the_end_of_the_first_retreat_ends_recovery_when_nobody_marks_it(
        retreat: bool) -> None:
    """Pulled back 0.4 rad at the shoulder and brought forward again: correction from when
    the hands turn back. Held where the policy left them: correction after a second."""
    rig = Rig(policy=_expert_policy())
    records = _segments(rig)
    rig.press(Button.START)
    rig.run(0.5)
    rig.press(Button.TAKE_OVER)
    rig.run(0.002)
    taken = rig.sim.time
    q = rig.leader_q()
    rig.hand = q
    rig.hand_stiffness = 4.0
    if retreat:
        for k in range(1, 31):  # a hand's smooth pull, over 0.6 s
            back = q.copy()
            back[1] -= 0.4 * k / 30  # the left shoulder's lift
            rig.hand = back
            rig.run(0.02)
        turned = rig.sim.time
        for k in range(29, -1, -1):
            forward = q.copy()
            forward[1] -= 0.4 * k / 30
            rig.hand = forward
            rig.run(0.02)
    rig.run(1.5)
    switch = next(t for t, s in records if s is Segment.CORRECTION)
    assert all(s is Segment.RECOVERY for t, s in records if taken < t < switch)
    if retreat:
        assert turned < switch < turned + 0.5
    else:
        assert taken + 0.95 < switch < taken + 1.15
    assert [a.message for a in rig.core.alerts if a.kind == "correction"] == [
        "recovery over: its retreat ended (or never began)"]
    rig.close()
