"""Pure pieces of the control process: control law, modes, safety checks, inputs, loop."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from contract.episode import Segment
from control.core import bilateral
from control.core.devices import JointState, base_command
from control.core.loop import FixedRateLoop
from control.core.modes import Event, Mode, ModeMachine, Source, step_label
from control.core.safety import (
    GrabConfig,
    GrabDetector,
    SafetyConfig,
    Watchdog,
    check_limits,
    limits_for,
    ramp_toward,
)
from control.operators.inputs import Button, InputBus, keyboard_thread
from control.robot import models

finite = st.floats(-3.0, 3.0, allow_nan=False)


@given(st.lists(finite, min_size=14, max_size=14), st.lists(finite, min_size=14, max_size=14),
       st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_bilateral_law_is_the_papers_equations(th_l, th_f, alpha, beta) -> None:
    th_l, th_f = np.array(th_l), np.array(th_f)
    dth_l, dth_f = th_l * 0.3, th_f * -0.2
    gains = bilateral.arm_gains(alpha=alpha, beta=beta)
    g_l, g_f = np.full(14, 0.5), np.full(14, -0.25)
    leader = JointState(th_l, dth_l, np.zeros(14), 0.0)
    follower = JointState(th_f, dth_f, np.zeros(14), 0.0)
    cmd_f = bilateral.follower_command(leader, g_f, gains)
    cmd_l = bilateral.leader_command(follower, g_l, gains)

    def motor(cmd, q, dq):  # what the MIT firmware computes
        return cmd.kp * (cmd.position - q) + cmd.kd * (cmd.velocity - dq) + cmd.torque

    tau_f = gains.kp * (th_l - th_f) + gains.kd * (dth_l - dth_f) + g_f
    tau_l = alpha * gains.kp * (th_f - th_l) + beta * gains.kd * (dth_f - dth_l) + g_l
    np.testing.assert_allclose(motor(cmd_f, th_f, dth_f), tau_f, atol=1e-9)
    np.testing.assert_allclose(motor(cmd_l, th_l, dth_l), tau_l, atol=1e-9)


def test_feedback_gains_change_at_run_time_and_are_validated() -> None:
    gains = bilateral.arm_gains(alpha=0.3, beta=0.3)
    softer = gains.with_feedback(0.1, 0.05)
    assert (softer.alpha, softer.beta) == (0.1, 0.05)
    with pytest.raises(ValueError):
        gains.with_feedback(1.5, 0.3)
    with pytest.raises(ValueError):
        bilateral.BilateralGains(gains.kp, gains.kd, inertia_compensation=0.95)


def test_inertia_compensation_and_acceleration_estimate() -> None:
    est = bilateral.AccelerationEstimate(2, cutoff_hz=1000.0)
    for k in range(200):
        t = k * 0.002
        est.update(np.array([2.0 * t, -t]), t)
    np.testing.assert_allclose(est.value, [2.0, -1.0], rtol=0.05)
    m = np.array([[2.0, 0.1], [0.1, 1.0]])
    np.testing.assert_allclose(bilateral.inertia_torque(m, est.value, 0.5),
                               0.5 * m @ est.value)


drivers = st.sampled_from([Source.NONE, Source.POLICY, Source.HUMAN])


@given(drivers, drivers, st.floats(0.0, 1.0))
def test_a_step_is_a_blend_only_while_a_hand_over_mixes_two_sources(
        driving: Source, handing_over: Source, weight: float) -> None:
    label, share = step_label(driving, handing_over, weight)
    mixing = weight > 0 and handing_over is not driving and driving is not Source.NONE
    assert (label is Source.BLEND) is mixing
    assert label is Source.BLEND or label is driving
    assert 0.0 <= share <= 1.0
    if not mixing:
        assert share == float(driving is Source.HUMAN)
    # The person's share is their part of the mix: the origin's if they handed over, the
    # rest if they are taking over.
    expected = (weight * (handing_over is Source.HUMAN)
                + (1 - weight) * (driving is Source.HUMAN))
    assert not mixing or share == pytest.approx(expected)


def test_the_hand_over_blend_labels_examples() -> None:
    P, H, N = Source.POLICY, Source.HUMAN, Source.NONE
    assert step_label(H, P, 0.75) == (Source.BLEND, 0.25)  # taking over: a quarter in
    assert step_label(P, H, 0.75) == (Source.BLEND, 0.75)  # handing back
    assert step_label(H, P, 0.0) == (H, 1.0)  # the blend is over
    assert step_label(P, P, 0.5) == (P, 0.0)  # resuming after its own hold
    assert step_label(N, P, 0.5) == (N, 0.0)  # stopped: nobody drives


def test_mode_machine_take_over_release_and_safe() -> None:
    modes = ModeMachine()
    assert modes.handle(Event.START_POLICY).reason == "no policy deployed"
    modes.policy_deployed = True
    assert modes.handle(Event.TAKE_OVER).accepted is False  # nothing to take over in IDLE
    modes.handle(Event.START_POLICY)
    assert (modes.mode, modes.source) == (Mode.POLICY, Source.POLICY)
    assert modes.handle(Event.TAKE_OVER).changed
    assert (modes.mode, modes.source) == (Mode.TELEOP, Source.HUMAN)
    assert not modes.handle(Event.TAKE_OVER).changed  # a second press changes nothing
    assert modes.handle(Event.RELEASE).after is Mode.POLICY
    assert modes.handle(Event.ESTOP).after is Mode.SAFE
    for event in (Event.START_TELEOP, Event.START_POLICY, Event.RELEASE, Event.STOP):
        tr = modes.handle(event)
        assert not tr.accepted and modes.mode is Mode.SAFE  # SAFE is sticky
    assert modes.handle(Event.RESET).after is Mode.IDLE
    modes.policy_deployed = False
    modes.handle(Event.START_TELEOP)
    assert not modes.handle(Event.RELEASE).accepted  # nobody to hand back to


def _leader_limits():
    robot = models.leader()
    return limits_for(robot.actuated_joint_names, robot.joint_limits())


def test_limit_checks_name_the_joint() -> None:
    limits = _leader_limits()
    cfg = SafetyConfig()
    ok = JointState(np.zeros(14), np.zeros(14), np.zeros(14), 0.0)
    assert check_limits("leader", ok, limits, cfg) == []
    q = np.zeros(14)
    q[3] = 0.2  # elbow range is [-2.6, 0]: 0.2 is past the 0.05 margin
    dq = np.zeros(14)
    dq[0] = 30.0
    tau = np.zeros(14)
    tau[6] = 5.0  # a 3 N·m wrist motor
    faults = check_limits("leader", JointState(q, dq, tau, 0.0), limits, cfg)
    kinds = {f.kind: f.detail for f in faults}
    assert set(kinds) == {"position_limit", "velocity_limit", "torque_limit"}
    assert "left_elbow" in kinds["position_limit"]
    assert "left_shoulder_pitch" in kinds["velocity_limit"]
    assert "left_wrist_pitch" in kinds["torque_limit"]
    bad = JointState(np.full(14, np.nan), np.zeros(14), np.zeros(14), 0.0)
    assert any(f.kind == "device" for f in check_limits("leader", bad, limits, cfg))


def test_watchdog_faults_within_one_period_of_silence() -> None:
    dog = Watchdog("follower", 0.002, SafetyConfig())
    assert dog.check(0.0, 0.000) is None
    assert dog.check(0.002, 0.002) is None
    assert dog.check(0.002, 0.004) is None  # one missed reply: still within the period
    fault = dog.check(0.002, 0.0041)
    assert fault is not None and fault.kind == "watchdog"
    assert dog.check(0.006, 0.006) is None  # fresh again


def test_grab_needs_the_residual_for_a_few_milliseconds() -> None:
    grab = GrabDetector(GrabConfig(threshold=1.0, hold_time=0.006, min_readings=3))
    big = np.array([0.0, 1.5])
    assert not grab.update(big, 0.000)
    assert not grab.update(np.array([0.2, 0.1]), 0.002)  # a bump, then quiet: restart
    assert not grab.update(big, 0.004)
    assert not grab.update(big, 0.008)
    assert grab.update(-big, 0.010)  # either sign counts


def test_at_a_slow_rate_a_grab_needs_several_readings_not_just_the_hold_time() -> None:
    """At 100 Hz two readings already span the 6 ms hold time; a late cycle's transient
    is one to three readings, a hand many more."""
    grab = GrabDetector(GrabConfig(threshold=1.0, hold_time=0.006, min_readings=5))
    big, quiet = np.array([1.6, 0.0]), np.zeros(2)
    t = iter(np.arange(0.0, 1.0, 0.01))
    for _ in range(3):  # transients of 1-3 readings never count
        assert not any([grab.update(big, next(t)) for _ in range(3)])
        assert not grab.update(quiet, next(t))
    held = [grab.update(big, next(t)) for _ in range(6)]
    assert held == [False] * 4 + [True, True]  # the fifth reading in a row, 40 ms on


def test_ramp_toward_is_bounded() -> None:
    out = ramp_toward(np.zeros(3), np.array([1.0, -0.001, 0.0]), 0.01)
    np.testing.assert_allclose(out, [0.01, -0.001, 0.0])


def test_input_bus_and_keyboard() -> None:
    bus = InputBus()
    keys = iter("tzrs ")
    keyboard_thread(bus, lambda: next(keys, "")).join(timeout=2)
    assert [e.button for e in bus.drain()] == [Button.TAKE_OVER, Button.RELEASE, Button.SAVE,
                                               Button.ESTOP]
    assert bus.drain() == []
    bus.set_axes(gripper=np.array([1.4, -0.2]), base=np.array([0.3, 0.0, 0.1]), torso=0.2)
    axes = bus.axes()
    np.testing.assert_array_equal(axes.gripper, [1.0, 0.0])
    assert axes.torso == 0.2
    axes.base[0] = 9.0  # a copy: the loop cannot corrupt the bus
    assert bus.axes().base[0] == 0.3


def test_fixed_rate_loop_keeps_the_period_and_counts_overruns() -> None:
    loop = FixedRateLoop(0.002, realtime=True)
    metrics = loop.run(lambda k: True, max_cycles=150)
    assert metrics.cycles == 150
    # Paced, not free-running (an empty cycle alone would do tens of kHz); the exact rate
    # is the benchmark's business, a loaded CI machine only bounds it from below.
    assert 200 < metrics.achieved_hz < 520
    assert metrics.overruns <= 30
    slow = FixedRateLoop(0.002, realtime=True)

    def cycle(k: int) -> bool:
        if k % 10 == 5:
            time.sleep(0.005)  # overruns the 2 ms period
        return True

    metrics = slow.run(cycle, max_cycles=40)
    assert metrics.overruns >= 4
    assert metrics.compute_max_frac > 2.0


def test_comms_watch_stops_a_robot_only_the_console_could_stop() -> None:
    from control.link.outage import CommsWatch

    console = CommsWatch(timeout_s=2.0, console_is_operator=True)
    assert console.check(1.0, Mode.POLICY) is None
    assert console.check(2.5, Mode.POLICY) == "fault"
    assert console.check(3.0, Mode.SAFE) is None  # reported once, and nothing moves now
    assert console.check(0.1, Mode.SAFE) is None
    assert console.check(2.5, Mode.IDLE) == "alert"  # idle: only reported
    assert console.check(9.0, Mode.TELEOP) == "fault"  # but it must not start moving
    leader = CommsWatch(timeout_s=2.0, console_is_operator=False)
    assert leader.check(2.5, Mode.POLICY) == "alert"  # the person at the leader can stop it
    assert leader.check(5.0, Mode.POLICY) is None
    assert leader.check(0.0, Mode.POLICY) is None
    assert leader.check(2.5, Mode.TELEOP) == "alert"  # a new outage is a new alert


def _observer_on_a_pendulum(dt: float, seconds: float, external: float, *,
                            friction: float = 0.0, known_friction: float | None = None,
                            swing: tuple[float, float] = (0.0, 0.0)) -> list[float]:
    """A 1-DOF arm (inertia 0.05 kg·m², no gravity, viscous ``friction``), held by a PD law
    on a setpoint swinging at (amplitude rad, frequency Hz), with a constant hand torque from
    t = 0, integrated finely and sampled by the observer every ``dt``; the observer is told
    ``known_friction``."""
    from control.core.safety import MomentumObserver

    inertia, kp, kd, h = 0.05, 20.0, 1.0, 1e-4
    q = v = 0.0
    observer = MomentumObserver(1, gain=60.0, damping=None if known_friction is None
                                else np.array([known_friction]))
    out, t, next_sample = [], 0.0, 0.0
    while t < seconds:
        goal = swing[0] * math.sin(2 * math.pi * swing[1] * t)
        tau = kp * (goal - q) - kd * v  # what the motor applies and reports
        if t >= next_sample - 1e-12:
            out.append(float(observer.update(t, np.array([[inertia]]), np.zeros((1, 1)),
                                             np.zeros(1), np.array([v]), np.array([tau]))[0]))
            next_sample += dt
        v += h * (tau + external - friction * v) / inertia
        q += h * v
        t += h
    return out


def test_momentum_observer_knows_the_joints_friction_from_the_description() -> None:
    """A leader swung fast (up to ~8 rad/s) with no hand on it reads nothing once the
    observer knows the joints' viscous friction; without it, the friction reads as a hand."""
    from control.robot.dynamics import RobotModel

    friction = float(RobotModel(models.leader()).damping()[0])
    assert friction > 0.0  # the description's, as MuJoCo has it
    swing = (0.8, 1.6)
    known = _observer_on_a_pendulum(0.002, 1.5, 0.0, friction=friction,
                                    known_friction=friction, swing=swing)
    unknown = _observer_on_a_pendulum(0.002, 1.5, 0.0, friction=friction, swing=swing)
    assert max(abs(r) for r in known) < 0.03
    assert max(abs(r) for r in unknown) > 0.3


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.04])
def test_momentum_observer_reads_a_hand_at_any_loop_rate_without_overshoot(dt: float) -> None:
    """At the 500 Hz loop and at a loop of 25 Hz (a slow emulated robot, a stalled cycle,
    K·dt = 2.4 where the Euler form diverges) it settles on the hand's torque."""
    r = _observer_on_a_pendulum(dt, seconds=1.0, external=1.5)
    assert r[-1] == pytest.approx(1.5, rel=0.05)
    assert max(r) < 1.5 * 1.1  # never reads a bigger hand than there is


_speed = st.floats(-50, 50, allow_nan=False)


@given(_speed, _speed, _speed, st.floats(0.01, 5))
def test_a_base_command_keeps_its_direction_and_yaw_within_the_speed_limit(
        forward: float, lateral: float, yaw: float, limit: float) -> None:
    cmd = base_command(forward, lateral, yaw, limit)
    assert math.hypot(cmd[0], cmd[1]) <= limit * (1 + 1e-12)
    assert cmd[2] == yaw  # the limit is on the planar speed only
    if math.hypot(forward, lateral) <= limit:
        assert (cmd[0], cmd[1]) == (forward, lateral)
    else:  # scaled down along the same direction
        assert math.isclose(cmd[0] * lateral, cmd[1] * forward, abs_tol=1e-9 * limit * 50)
        assert cmd[0] * forward >= 0 and cmd[1] * lateral >= 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_base_command_is_refused(bad: float) -> None:
    for args in ((bad, 0.0, 0.0), (0.0, bad, 0.0), (0.0, 0.0, bad)):
        with pytest.raises(ValueError, match="NaN or inf"):
            base_command(*args, 1.0)


def _walk(segments, path: list[float], dt: float = 0.05) -> list[Segment]:
    """The segment after each step of a take-over whose left hand moves along x by
    ``path`` (m from where it was taken over), the right hand still."""
    out = []
    for k, x in enumerate(path):
        segments.update(k * dt, np.array([[x, 0.0, 0.0], [0.0, 0.0, 0.0]]))
        out.append(segments.current)
    return out


def test_recovery_ends_at_the_end_of_the_first_retreat() -> None:
    from control.core.segments import RetreatRule, TakeOverSegments

    R, C = Segment.RECOVERY, Segment.CORRECTION
    rule = RetreatRule(least=0.03, turn=0.02, still=0.005, still_for=0.3, no_retreat_after=1.0)
    seg = TakeOverSegments(rule)
    assert seg.current is Segment.NONE and not seg.update(0.0, np.zeros((2, 3)))
    seg.take_over()
    # Back 10 cm, then forward: correcting once it has come 2 cm back from the farthest.
    assert _walk(seg, [0.0, 0.02, 0.05, 0.08, 0.10, 0.09, 0.07, 0.05]) == [R] * 6 + [C] * 2
    seg.end()
    assert seg.current is Segment.NONE
    seg.take_over()
    # Back 6 cm and held there: correcting after 0.3 s still.
    assert _walk(seg, [0.0, 0.03, 0.06, *[0.06] * 8]) == [R] * 8 + [C] * 3
    seg.take_over()
    # Never 3 cm away: no retreat, correcting after a second.
    assert _walk(seg, [0.01 * (k % 2) for k in range(25)]) == [R] * 20 + [C] * 5
    seg.take_over()
    assert seg.mark() and seg.current is C and not seg.mark()  # the mark wins, once
    only_marks = TakeOverSegments(None)
    only_marks.take_over()
    assert _walk(only_marks, [0.0, 0.1, 0.0, 0.0] * 10) == [R] * 40
    with pytest.raises(ValueError, match="positive"):
        RetreatRule(least=0.0)


@given(st.lists(st.floats(-0.2, 0.2), max_size=80), st.integers(0, 80))
def test_a_take_over_recovers_first_and_corrects_after(path: list[float], mark_at: int) -> None:
    from control.core.segments import TakeOverSegments

    seg = TakeOverSegments()
    seg.take_over()
    seen = []
    for k, x in enumerate(path):
        if k == mark_at:
            seg.mark()
        seg.update(k * 0.05, np.array([[x, 0.0, 0.0], [0.0, x, 0.0]]))
        seen.append(seg.current)
    assert seen == sorted(seen)  # RECOVERY (1) never after CORRECTION (2)
    assert set(seen) <= {Segment.RECOVERY, Segment.CORRECTION}
    assert mark_at >= len(path) or seen[mark_at] is Segment.CORRECTION
