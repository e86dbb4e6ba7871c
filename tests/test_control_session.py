"""Whole episodes through the control process: a simulated operator teaching a policy, the
episodes it records, and the teleoperated warm-up demonstrations."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from contract.episode import Segment, Source, load_episode, validate_episode
from control.core.bilateral import FollowerGains
from control.core.controller import ControllerConfig
from control.core.timing import Timing, physics_steps
from control.operators.inputs import InputBus
from control.operators.simulated import OperatorConfig, SimulatedOperator
from control.policy.runner import RunnerConfig
from control.policy.scripted import Degradation, ExpertPolicy
from control.robot import models
from control.session import ControlSession, SimRunConfig
from control.session.plant import SimPlant
from control.session.recording import recorder_factory
from control.tasks import make_task
from control.tasks.base import ActionLayout, Observation
from control.tasks.env import EnvConfig, TaskEnv


def _session(tmp_path: Path | None, seed: int = 1, policy: bool = True,
             operator: OperatorConfig | None = None) -> ControlSession:
    config = SimRunConfig(task="pick", episodes=1, seed=seed,
                          runner=RunnerConfig(replan_every=1),
                          operator_config=operator or OperatorConfig())
    pol = None
    if policy:
        pol = ExpertPolicy(make_task("pick"), models.follower(),
                           degradation=Degradation(spell_probability=0.08), seed=seed)
    factory = None
    if tmp_path is not None:
        env_probe = ControlSession(config, None)
        objects = env_probe.env.task.objects(env_probe.env.sim)
        env_probe.close()
        factory = recorder_factory(tmp_path, models.follower(), models.leader(), objects,
                                   task="pick", session_id="test", operator="simulated",
                                   fps=20, cameras={}, realtime=False)
    return ControlSession(config, pol, factory)


def test_a_simulated_dagger_episode_records_who_drove_and_what_the_policy_proposed(
        tmp_path: Path) -> None:
    session = _session(tmp_path)
    [summary] = session.run()
    session.close()
    assert summary.saved is not None and summary.interventions >= 1
    episode_dir = Path(summary.saved)
    assert validate_episode(episode_dir) == []
    episode = load_episode(episode_dir)
    meta, steps = episode.meta, episode.steps
    source = steps["source"]
    assert set(np.unique(source)) <= {int(Source.POLICY), int(Source.HUMAN), int(Source.BLEND)}
    assert (source == Source.HUMAN).any() and (source == Source.POLICY).any()
    assert meta.num_steps == len(source) == summary.steps
    assert meta.num_human_steps == summary.human_steps == int((source == Source.HUMAN).sum())
    # Interventions as segments: each opens with the hand-over's blend (100 ms: two steps at
    # 20 Hz at most), the person's share of the mixed action growing, then the person's own.
    share = steps["human_share"].reshape(-1)
    assert len(meta.interventions) == summary.interventions
    for start, end in meta.interventions:
        assert source[start - 1] == Source.POLICY
        blend = np.flatnonzero(source[start:end] == Source.BLEND)
        assert 1 <= len(blend) <= 2 and list(blend) == list(range(len(blend)))
        assert np.all(source[start + len(blend):end] == Source.HUMAN)
        assert np.all(np.diff(share[start:end]) >= 0) and 0 <= share[start] < 1
        assert np.all(share[start + len(blend):end] == 1)
    assert np.all(share[source == Source.POLICY] == 0)
    # Each take-over recovers, then corrects from where the operator's expert is back on
    # its demonstrations' path (it marks that with the handle's button).
    segment = steps["takeover_segment"].reshape(-1)
    inside = np.zeros(len(source), bool)
    for start, end in meta.interventions:
        inside[start:end] = True
        part = segment[start:end]
        assert np.all(part != Segment.NONE) and np.all(np.diff(part) >= 0)
    assert np.all(segment[~inside & (source != Source.BLEND)] == Segment.NONE)
    assert (segment == Segment.RECOVERY).any() and (segment == Segment.CORRECTION).any()
    # The policy's proposal is there throughout, also while the person drives.
    proposal = steps["proposal"]
    human = source == Source.HUMAN
    assert np.isfinite(proposal[human]).all(axis=1).mean() > 0.9
    assert np.isfinite(proposal[~human]).all(axis=1).mean() > 0.9
    # While the person drives, the action sent is the leader's pose, not the proposal.
    layout = ActionLayout.for_robot(models.follower())
    arm = [layout.index(n) for n in models.leader().actuated_joint_names]
    tail = [i for s, e in meta.interventions for i in range(s + 3, e)]
    np.testing.assert_allclose(steps["action"][tail][:, arm],
                               steps["leader_position"][tail], atol=0.05)
    assert meta.labels.success == summary.success
    assert list(meta.labels.subtasks) == ["lift", "place"]


def test_a_reset_after_an_e_stop_leaves_safe_and_keeps_the_episode(tmp_path: Path) -> None:
    """RESET in SAFE only leaves SAFE; outside it, RESET resets the scene and drops the
    episode. Both are the one button: the one after an e-stop must not lose the recording."""
    from control.operators.inputs import Button

    session = _session(tmp_path, policy=False)
    session.config = replace(session.config, episode_seconds=2.0)
    pressed: list[str] = []

    def buttons(core, t: float) -> None:
        if t > 0.5 and not pressed:
            session.bus.press(Button.ESTOP, "test")
            pressed.append("estop")
        elif t > 1.0 and pressed == ["estop"] and core.mode.name == "SAFE":
            session.bus.press(Button.RESET, "test")
            pressed.append("reset")

    session.on_status = buttons
    summary = session.episode(0)
    session.close()
    assert pressed == ["estop", "reset"]
    assert "safe: e-stop" in summary.alerts
    assert summary.saved is not None and summary.sim_time >= 1.9, summary
    assert validate_episode(Path(summary.saved)) == []


def test_simulated_teaching_is_deterministic_for_a_seed() -> None:
    def run() -> tuple:
        session = _session(None, seed=3)
        [summary] = session.run()
        session.close()
        return (summary.steps, summary.human_steps, summary.interventions, summary.success,
                round(summary.sim_time, 6))

    assert run() == run()


def test_warm_up_demonstrations_through_the_leader_succeed(tmp_path: Path) -> None:
    session = _session(tmp_path, seed=1, policy=False)
    [summary] = session.run()
    session.close()
    assert summary.success
    assert summary.human_steps == summary.steps  # a demonstration: the person drove it all
    episode = load_episode(Path(summary.saved or ""))
    assert np.all(episode.steps["source"] == Source.HUMAN)
    assert np.isnan(episode.steps["proposal"]).all()  # no policy, no proposal


@pytest.mark.parametrize("seed", [100003, 100007])
def test_one_handed_demonstrations_to_the_far_end_of_the_bin_succeed(seed: int) -> None:
    """A short bar for the left hand, the bin at its right-most place: through the leader
    the left arm holds the bar 1.5-2.5 cm off the drop spot at the edge of its reach. With a
    1.5 cm tolerance the operator hovered there until the time ran out (8 of 40 warm-up
    demonstrations failed this way); these seeds are two of them."""
    session = _session(None, seed=seed, policy=False)
    [summary] = session.run()
    session.close()
    assert session.env.episode["task_type"] == "short_left"
    assert summary.success and summary.steps < 150


def test_a_demonstration_through_the_leader_reaches_a_tomato_at_the_back_of_the_cabinet(
        ) -> None:
    """The tomato at the back of its region: on the reach line to its centre the palm
    caught the cabinet top's front edge and the hand on the leader stopped 12 cm short,
    where the direct expert's stiff arm slid past; the expert now grasps 1 cm lower."""
    config = SimRunConfig(task="kitchen", episodes=1, seed=100018,
                          runner=RunnerConfig(replan_every=1))
    session = ControlSession(config, None)
    [summary] = session.run()
    session.close()
    assert session.env.episode["tomato"][0] > 0.735
    assert summary.success


class _FixedExpert:
    on_path = True

    def __init__(self, action: np.ndarray) -> None:
        self.action = action

    def act(self, obs):
        return self.action.copy()


def test_paper_rule_drives_the_blend_and_gated_rule_has_hysteresis() -> None:
    session = _session(None, policy=False)
    sim, robot = session.env.sim, session.env.robot
    layout = session.env.layout
    arm = [layout.index(n) for n in models.leader().actuated_joint_names]
    expert_action = np.zeros(layout.size)
    obs = session.env.reset(0)
    from control.core.modes import Mode

    paper = SimulatedOperator(_FixedExpert(expert_action), robot, InputBus(), sim,
                              OperatorConfig(rule="paper", epsilon=0.2, beta=0.25))
    proposal = expert_action.copy()
    proposal[arm] = 0.4  # disagrees by 0.4 > eps
    paper.observe(obs, proposal, Mode.POLICY)
    assert paper.driving and paper.interventions == 1
    assert paper.target is not None
    np.testing.assert_allclose(paper.target, np.clip(0.75 * 0.4, paper.hand._lower,
                                                     paper.hand._upper))
    paper.observe(obs, expert_action + 0.1, Mode.TELEOP)  # back within eps: hands off
    assert not paper.driving and paper.target is None

    gated = SimulatedOperator(_FixedExpert(expert_action), robot, InputBus(), sim,
                              OperatorConfig(rule="gated", epsilon=0.2, release_epsilon=0.05,
                                             takeover_steps=2, release_steps=3))
    gated.observe(obs, proposal, Mode.POLICY)
    assert not gated.driving  # one bad step is not enough
    gated.observe(obs, proposal, Mode.POLICY)
    assert gated.driving
    for _ in range(2):
        gated.observe(obs, expert_action + 0.1, Mode.TELEOP)  # better, not yet on track
    assert gated.driving
    for k in range(3):
        gated.observe(obs, expert_action + 0.01, Mode.TELEOP)
        assert gated.driving == (k < 2)
    session.close()


@pytest.mark.parametrize("bad", ["nan"])
def test_a_non_finite_proposal_counts_as_off_track(bad: str) -> None:
    session = _session(None, policy=False)
    obs = session.env.reset(0)
    from control.core.modes import Mode

    op = SimulatedOperator(_FixedExpert(np.zeros(session.env.layout.size)), session.env.robot,
                           InputBus(), session.env.sim,
                           OperatorConfig(rule="gated", takeover_steps=1))
    op.observe(obs, np.full(session.env.layout.size, np.nan), Mode.POLICY)
    assert op.driving and op.last_disagreement == float("inf")
    session.close()


@pytest.mark.parametrize("rule", ["gated", "paper"])
def test_the_operator_waits_for_the_first_proposal(rule: str) -> None:
    # At an episode's start the first chunk is still being computed: that is no reason to
    # take over, and for the paper rule no reason to let go either.
    session = _session(None, policy=False)
    obs = session.env.reset(0)
    from control.core.modes import Mode

    op = SimulatedOperator(_FixedExpert(np.zeros(session.env.layout.size)), session.env.robot,
                           InputBus(), session.env.sim,
                           OperatorConfig(rule=rule, takeover_steps=1))  # type: ignore[arg-type]
    for _ in range(3):
        op.observe(obs, None, Mode.POLICY)
    assert not op.driving and op.interventions == 0
    op.observe(obs, np.full(session.env.layout.size, 5.0), Mode.POLICY)
    assert op.driving
    op.observe(obs, None, Mode.TELEOP)
    assert op.driving
    session.close()


def _watching(bus: InputBus, config: OperatorConfig
              ) -> tuple[ControlSession, Observation, np.ndarray, SimulatedOperator]:
    """A scene, and a simulated operator in it whose expert always wants the same action."""
    session = _session(None, policy=False)
    obs = session.env.reset(0)
    action = np.zeros(session.env.layout.size)
    return session, obs, action, SimulatedOperator(_FixedExpert(action), session.env.robot,  # type: ignore[arg-type]
                                                   bus, session.env.sim, config)


@pytest.mark.parametrize("rule", ["gated", "paper"])
def test_a_policy_that_gets_nothing_done_is_taken_over_after_the_patience(rule: str) -> None:
    # Wandering right beside the expert's next step (no disagreement) but finishing
    # nothing: a person gives it `patience` seconds, then drives to the next subtask.
    from dataclasses import replace

    from control.core.modes import Mode

    session, obs, action, op = _watching(InputBus(), OperatorConfig(rule=rule, patience=2.0))  # type: ignore[arg-type]

    def at(t: float, progress: tuple[bool, ...], mode: Mode = Mode.POLICY) -> None:
        op.observe(replace(obs, time=t), action, mode, progress)

    for k in range(40):  # 2 s, and the first subtask done at 1.5 s: the wait starts over
        at(0.05 * k, (k >= 30, False))
    assert not op.driving
    for k in range(40, 72):
        at(0.05 * k, (True, False))
    assert op.driving and op.stalls == 1 and op.interventions == 1
    for k in range(72, 100):  # on track, yet the person finishes the stuck part first
        at(0.05 * k, (True, False), Mode.TELEOP)
    assert op.driving
    for k in range(100, 120):  # the robot in TELEOP while the person drives, as it would be
        at(0.05 * k, (True, True), Mode.TELEOP if op.driving else Mode.POLICY)
    assert not op.driving and op.interventions == 1  # done: handed back under the usual rule
    session.close()


@pytest.mark.parametrize("rule", ["gated", "paper"])
def test_the_operator_drives_when_the_robot_went_over_to_it_unasked(rule: str) -> None:
    # The controller switches POLICY → TELEOP by itself on a grab it felt on the leader (a
    # jerky policy's leader lags behind it and can read as one). The person's hand is on
    # the handle: they drive, rather than leave a standing leader to be recorded as their
    # labels up to the step limit; under the paper rule they hand back at once.
    from control.core.modes import Mode
    from control.operators.inputs import Button

    bus = InputBus()
    session, obs, action, op = _watching(bus, OperatorConfig(rule=rule, epsilon=10.0,  # type: ignore[arg-type]
                                                             patience=None))
    op.observe(obs, action, Mode.POLICY)
    op.observe(obs, action, Mode.TELEOP)  # as right after the person's own release
    assert not op.driving and op.target is None
    for _ in range(3):
        op.observe(obs, action, Mode.TELEOP)
    presses = [e.button for e in bus.drain()]
    assert op.interventions == 1 and Button.TAKE_OVER not in presses
    if rule == "gated":
        assert op.driving and op.target is not None
    else:
        assert not op.driving and presses == [Button.RELEASE]
    session.close()


class _SteppingExpert:
    """An expert whose arm targets move by ``step`` rad per call, from a base action."""

    on_path = True

    def __init__(self, action: np.ndarray, step: float) -> None:
        self.action = action.copy()
        self.step = step

    def act(self, obs):
        self.action[:7] += self.step
        return self.action.copy()


def _stuck_operator(session: ControlSession, expert: object, config: OperatorConfig,
                    teleop_only: bool):

    bus = InputBus()
    op = SimulatedOperator(expert, session.env.robot, bus, session.env.sim, config,  # type: ignore[arg-type]
                           teleop_only=teleop_only)
    if not teleop_only:
        op._take_over()
    bus.drain()
    return op, bus


@pytest.mark.parametrize("teleop_only", [False, True])
def test_a_person_whose_commands_stand_still_with_a_subtask_left_gives_up(
        teleop_only: bool) -> None:
    # Stuck: their own commands standing still, a subtask left. After `give_up_still` s
    # they press save (kept as a failure) rather than stand by to the step limit; commands
    # that move, or a subtask getting done, restart the wait.
    from dataclasses import replace

    from control.core.modes import Mode
    from control.operators.inputs import Button

    session = _session(None, policy=False)
    obs = session.env.reset(0)
    action = np.zeros(session.env.layout.size)
    expert = _SteppingExpert(action, 0.02)
    op, bus = _stuck_operator(session, expert, OperatorConfig(give_up_still=1.0, give_up=None,
                                                              patience=None), teleop_only)

    def at(t: float, progress: tuple[bool, bool] = (False, False)) -> None:
        op.observe(replace(obs, time=t), action, Mode.TELEOP, progress)

    for k in range(40):  # 2 s of moving commands
        at(0.05 * k)
    expert.step = 0.005  # jitter: 0.045 rad in all over the next 0.45 s, then still
    for k in range(40, 49):
        at(0.05 * k)
    expert.step = 0.0
    for k in range(49, 59):
        at(0.05 * k)
    for k in range(59, 78):  # a subtask done at 2.95 s: the wait starts over
        at(0.05 * k, (True, False))
    assert not op.gave_up and not any(e.button is Button.SAVE for e in bus.drain())
    for k in range(78, 82):  # 1.1 s after the subtask, still: gives up
        at(0.05 * k, (True, False))
    assert op.gave_up
    assert [e.button for e in bus.drain()].count(Button.SAVE) == 1
    at(4.5, (True, False))
    assert not any(e.button is Button.SAVE for e in bus.drain())  # once
    session.close()


def test_a_person_driving_without_getting_anything_done_gives_up() -> None:
    # Busy but going nowhere (the expert re-grasping a wedged bar in a loop): after
    # `give_up` s of driving with no subtask done since they took over, they end it.
    from dataclasses import replace

    from control.core.modes import Mode
    from control.operators.inputs import Button

    session = _session(None, policy=False)
    obs = session.env.reset(0)
    action = np.zeros(session.env.layout.size)
    op, bus = _stuck_operator(session, _SteppingExpert(action, 0.02),
                              OperatorConfig(give_up_still=None, give_up=2.0, patience=None),
                              teleop_only=False)

    def at(t: float, progress: tuple[bool, bool]) -> None:
        op.observe(replace(obs, time=t), action, Mode.TELEOP, progress)

    for k in range(30):  # 1.5 s, then the first subtask done: the wait starts over
        at(0.05 * k, (False, False))
    for k in range(30, 68):  # 1.85 s more
        at(0.05 * k, (True, False))
    assert not op.gave_up
    for k in range(68, 74):
        at(0.05 * k, (True, False))
    assert op.gave_up and [e.button for e in bus.drain()].count(Button.SAVE) == 1
    session.close()


def test_the_simulated_operator_is_set_from_the_control_command() -> None:
    from control.process import check, operator_config
    from robocopilot.control_report import parse

    def config(*extra: str) -> OperatorConfig:
        return operator_config(check(parse(["--task", "pick", *extra])))

    assert config() == OperatorConfig()
    tolerant = config("--operator-epsilon", "1.5", "--operator-patience", "12",
                      "--answer-help")
    assert tolerant == OperatorConfig(epsilon=1.5, patience=12.0, answer_help=True)


@pytest.mark.parametrize(("extra", "message"), [
    (["--operator-epsilon", "0.1"], "must be above the release threshold of 0.12 rad"),
    (["--operator", "keyboard", "--operator-patience", "3"], "are for the simulated operator"),
    (["--operator-patience", "-1"], "--operator-patience must be a positive number, got -1"),
    (["--operator-epsilon", "nan"], "--operator-epsilon must be a positive number, got nan"),
    (["--operator-epsilon", "wide"], "Error parsing --operator-epsilon"),
])
def test_bad_simulated_operator_settings_are_refused(extra: list[str], message: str,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    from robocopilot.cli import main

    try:
        status = main(["control", "--task", "pick", *extra])
    except SystemExit as exc:  # refused while parsing the arguments
        status = exc.code  # type: ignore[assignment]
    assert status == 2
    assert message in capsys.readouterr().err


class _Still:
    """A policy that asks the robot to stay where it is: an episode then runs to its limit."""

    obs_horizon = 1
    action_dt = 0.05

    def __init__(self, action_size: int) -> None:
        self.action_size = action_size

    def infer(self, history: list[Observation]) -> np.ndarray:
        q = history[-1].joint_position
        action = np.zeros(self.action_size)
        action[: len(q)] = q
        return np.tile(action, (8, 1))


@pytest.mark.parametrize("rate", [250, 500])
def test_simulated_time_keeps_the_joint_loops_clock_and_an_episode_lasts_its_limit(
        rate: int) -> None:
    """At any joint rate a cycle is one period of simulated time, so an episode cut at 6 s
    of simulated time ends there (the cycle budget, limit + 5 s of cycles, would cut it at
    half its time if a 250 Hz cycle stepped the physics only once)."""
    config = SimRunConfig(task="pick", operator="none", episode_seconds=6.0,
                          controller=ControllerConfig(timing=Timing.at(rate)))
    session = ControlSession(config, _Still(ActionLayout.for_robot(models.follower()).size))
    try:
        summary = session.episode(0)
        cycles = session.metrics().cycles
    finally:
        session.close()
    assert summary.sim_time == pytest.approx(6.0, abs=0.1)
    assert summary.sim_time == pytest.approx(cycles / rate, abs=1.5 / rate)
    assert summary.steps == pytest.approx(6.0 / 0.05, abs=2)  # recorded at the policy rate


def test_a_joint_period_that_is_not_whole_physics_steps_is_refused() -> None:
    assert physics_steps(0.002, 0.002) == 1 and physics_steps(0.004, 0.002) == 2
    for period in (0.003, 0.001):
        with pytest.raises(ValueError, match="not a whole number"):
            physics_steps(period, 0.002)
    with pytest.raises(ValueError, match="not a whole number"):
        ControlSession(SimRunConfig(task="pick",
                                    controller=ControllerConfig(timing=Timing.at(300))))


def test_timing_refuses_periods_that_cannot_run() -> None:
    assert Timing.at(250).joint_period == pytest.approx(0.004) and Timing().fps == 20
    for bad in (dict(joint_period=0.0), dict(policy_period=-0.05),
                dict(joint_period=0.01, policy_period=0.005)):
        with pytest.raises(ValueError):
            Timing(**bad)


def test_the_session_owns_the_timing_and_the_gains_its_task_env_runs_on() -> None:
    gains = FollowerGains(gripper_kp=2000.0, torso_kd=2500.0)
    config = SimRunConfig(task="pick", operator="none", controller=ControllerConfig(
        timing=Timing(joint_period=0.004, policy_period=0.1), gains=gains))
    session = ControlSession(config)
    try:
        assert session.env.config.timing == config.controller.timing
        assert session.env.config.gains == gains
        assert session.env.substeps == 50  # 0.1 s of 2 ms physics steps per action
        grip = session.env.layout.joint_names.index("left_gripper")
        assert session.env._kp[grip] == 2000.0
    finally:
        session.close()
    # A plant made elsewhere (the buses, the rollouts) must act on the controller's clock.
    env = TaskEnv(make_task("pick"), EnvConfig(timing=Timing(policy_period=0.1)),
                  with_leader=True)
    try:
        with pytest.raises(ValueError, match=r"acts every 0\.1 s"):
            ControlSession(SimRunConfig(task="pick", operator="none"), plant=SimPlant(env))
    finally:
        env.sim.close()
