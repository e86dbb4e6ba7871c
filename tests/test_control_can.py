"""The whole control process on the CAN backend: the example robot's buses switched to
python-can's virtual interface, emulated motors and base with MuJoCo behind them."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from control.core.devices import MotorCommand
from control.core.timing import Timing
from control.hardware.canlog import Decoder, parse_line
from control.hardware.config import ConfigError, as_virtual, load_config
from control.hardware.plant import CanPlant, is_emulated
from control.session import ControlSession, SimRunConfig
from control.tasks import make_task
from control.tasks.env import TaskEnv
from tests.test_hardware_backend import EXAMPLE

RATE = 100.0  # Hz: the emulators share this interpreter with the host (see issue notes)
ARMS = np.r_[0:14]  # the arm joints lead the follower's layout, in the leader's order


def emulated_plant(base_feedback_timeout: float | None = None, pipelined: bool = False,
                   **kwargs) -> CanPlant:
    """The example robot on emulators in this process. Its buses are pipelined to reach the
    bus limit at 500 Hz; at RATE that buys nothing and puts a period more (10 ms) between a
    reading and the torque made from it, and a leader floating through a long hold drifts
    under load (0.2-1.1 rad in a 1.5 s hold beside the suite, 0.06-0.28 in order): these
    tests run in order unless they are about pipelining (the command-line run keeps it)."""
    config = as_virtual(load_config(EXAMPLE), uuid.uuid4().hex)
    config = replace(config, buses=tuple(replace(b, pipelined=pipelined)
                                         for b in config.buses))
    if base_feedback_timeout is not None:
        assert config.base is not None
        config = replace(config, base=replace(config.base,
                                              feedback_timeout=base_feedback_timeout))
    return CanPlant(TaskEnv(make_task("pick"), with_leader=True), config,
                    reply_timeout=0.6 / RATE, **kwargs)


class SlowSink:
    """A recorder whose finish takes 1.5 s (video encoding, a slow disk)."""

    def __init__(self) -> None:
        self.steps = 0
        self.follower_arms: list[np.ndarray] = []
        self.leader: list[np.ndarray] = []

    def append(self, record, frames) -> None:
        self.steps += 1
        self.follower_arms.append(record.follower.position[ARMS])
        self.leader.append(record.leader.position)

    def finish(self, outcome) -> str | None:
        time.sleep(1.5)
        return None

    def discard(self) -> None:
        pass


class _SlowToStopRunner:
    """Stands for a policy runner whose thread takes a while to end; notes whether the
    motors were still in motor mode when it was asked to."""

    def __init__(self, emulators) -> None:
        self.emulators = emulators
        self.motors_enabled_at_close: bool | None = None

    def close(self) -> None:
        self.motors_enabled_at_close = any(emu.snapshot(i).enabled
                                           for emu in self.emulators.values()
                                           for i in emu.motors)
        time.sleep(0.5)


def test_teleop_episodes_through_the_buses_hold_the_robot_between_them():
    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig

    # The base's feedback may lag on a loaded machine (210 ms seen beside a training run):
    # this test is about the hold between episodes, not the base's deadline.
    plant = emulated_plant(base_feedback_timeout=1.0)
    sinks: list[SlowSink] = []

    def sink(seed, info):
        time.sleep(1.5)  # a recorder slow to open (a slow disk, camera pipelines starting)
        sinks.append(SlowSink())
        return sinks[-1]

    config = SimRunConfig("pick", episodes=2, controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=10.0)))
    session = ControlSession(config, None, sink, plant=plant)
    assert plant.coupling is not None
    try:
        summaries = session.run()
        emulators = plant.coupling.emulators.motors
        silences = [emu.snapshot(i).longest_silence for emu in emulators.values()
                    for i in emu.motors]
        enabled = [emu.snapshot(i).enabled for emu in emulators.values() for i in emu.motors]
        session.runner = slow_runner = _SlowToStopRunner(emulators)  # type: ignore[assignment]
    finally:
        session.close()
    # The policy's thread winding down (up to seconds) came after the arms had sunk under
    # damping and been let go: nothing commands the motors while it does.
    assert slow_runner.motors_enabled_at_close is False
    for s in summaries:
        assert not any(a.startswith(("safe", "refused")) for a in s.alerts), s.alerts
        assert s.steps == s.human_steps > 20
    assert [k.steps for k in sinks] == [s.steps for s in summaries]
    moved = []
    for k in sinks:
        # The follower went with the leader, through the buses.
        follower, leader = np.array(k.follower_arms), np.array(k.leader)
        assert np.abs(follower - leader).mean() < 0.05
        moved.append(np.ptp(leader, axis=0).max())
    # The operator moved the leader. Under heavy load (the training tests beside this one)
    # an episode has been seen where it barely did (see issue 6's notes): one must.
    assert max(moved) > 0.3, moved
    assert all(enabled)
    # Each episode's recorder took 1.5 s to open and 1.5 s to finish: the robot was held
    # meanwhile. Alone this test sees 0.03 s of silence at most (0.05 s beside two CPU
    # hogs); beside the suite's training tests 0.71 s was seen once, so the bound is 1 s,
    # still under what one unheld open or finish would leave.
    assert max(silences) < 1.0
    after = [emu.snapshot(i) for emu in plant.coupling.emulators.motors.values()
             for i in emu.motors]
    # On close the motors leave motor mode (after sinking under damping).
    assert not any(m.enabled for m in after)


def test_a_reset_reads_the_new_pose_before_the_episode_holds_it():
    """The reset teleports the simulated arms; the readings the episode starts from answer
    a command sent after it, also on the example's pipelined buses (whose read answers the
    command before): a hold at the old pose would yank the arms back across the scene."""
    plant = emulated_plant(pipelined=True)
    assert all(bus.pipelined for bus in (*plant.follower.buses, *plant.leader.buses))
    try:
        plant.start()
        start = plant.follower.read().position.copy()
        elbow = list(plant.follower.joint_names).index("left_elbow")
        target = start.copy()
        target[elbow] += 0.4
        kp = np.where(np.arange(len(start)) == elbow, 30.0, 5.0)
        for _ in range(100):  # one second at 100 Hz toward the displaced pose
            plant.follower.write(MotorCommand.pd(target, kp=kp, kd=np.full(len(start), 1.0)))
            plant.leader.write(MotorCommand.damping(len(plant.leader.joint_names), 0.5))
            plant.follower.read()
            plant.leader.read()
            time.sleep(1 / RATE)
        moved = plant.follower.state().position[elbow]
        assert abs(moved - start[elbow]) > 0.2
        plant.reset(1, "train")
        with plant.world():
            placed = plant.env.sim.follower.read().position[elbow]
        assert abs(placed - moved) > 0.2
        assert plant.follower.state().position[elbow] == pytest.approx(placed, abs=0.05)
    finally:
        plant.close()


def test_before_start_brings_a_drifted_simulated_leader_back_to_the_follower():
    """A leader that sank while the robot was held (a loaded host's late cycles) starts the
    episode where the follower is, as a person would bring it, not refused 0.6 rad away."""
    from control.core.safety import alignment_error

    plant = emulated_plant()
    try:
        plant.start()
        sim = plant.env.sim
        assert sim.leader is not None
        arm = [plant.env.layout.index(n) for n in sim.leader.joint_names]

        def sink() -> None:
            q = sim.leader.read().position
            sim.set_leader_positions(dict(zip(sim.leader.joint_names, q + 0.8, strict=True)))
            sim.forward()

        assert plant.coupling is not None
        plant.coupling.world(sink)
        # A loaded host may answer the first exchanges from before the sink (replies the
        # emulator threads sent late): exchange until the readings are the sunk leader's.
        for _ in range(100):
            for group in (plant.follower, plant.leader):
                group.write(MotorCommand.damping(len(group.joint_names), 0.5))
            follower = plant.follower.exchange().position[arm]
            drift = alignment_error(plant.leader.exchange().position, follower)
            if drift > 0.6:
                break
        assert drift > 0.6
        plant.before_start()
        assert alignment_error(plant.leader.state().position, follower) < 0.05
    finally:
        plant.close()


def test_control_command_on_the_emulated_robot_records_and_logs_every_frame(tmp_path):
    out, log = tmp_path / "episodes", tmp_path / "bus.log"
    result = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "control", "--backend", "can", "--config",
         str(EXAMPLE), "--emulate", "--task", "pick", "--rate", str(int(RATE)),
         "--out", str(out), "--log-can", str(log), "--json"],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    episode = report["episodes"][0]
    assert episode["saved"] and Path(episode["saved"]).is_dir()
    assert episode["steps"] > 20
    lines = log.read_text().splitlines()
    decoder = Decoder.for_config(load_config(EXAMPLE))  # the real robot's channel names
    decoded = [decoder.decode(parse_line(line)) for line in lines]
    kinds = {d["kind"] for d in decoded}
    assert {"special", "command", "reply"} <= kinds
    specials = [d for d in decoded if d["kind"] == "special"]
    # Motor mode on at the start and off at the end, on every one of the 31 motors; never a
    # set-zero (that would re-zero a calibrated arm).
    assert sum(d["special"] == "enter_motor_mode" for d in specials) == 31
    assert sum(d["special"] == "exit_motor_mode" for d in specials) == 31
    assert not any(d["special"] == "set_zero" for d in specials)
    commands = [d for d in decoded if d["kind"] == "command"]
    assert len(commands) > 31 * 100 and all(np.isfinite(d["position"]) for d in commands)
    assert any(d["kind"] == "base" and d["frame"] == "motion_command" for d in decoded)


@pytest.mark.parametrize(("extra", "message"), [
    (["--backend", "can"], "--backend can needs --config"),
    (["--backend", "can", "--config", str(EXAMPLE)], "--operator simulated needs the "
                                                     "emulated robot"),
    (["--config", str(EXAMPLE)], "are for --backend can"),
    (["--backend", "can", "--config", "no/such.toml", "--emulate"], "no/such.toml"),
    (["--backend", "can", "--config", str(EXAMPLE), "--emulate", "--log-can",
      "no/such/dir/bus.log"], "no such directory"),
    # The real robot measures no object poses: a policy of the simulator's state cannot
    # run on its buses, even on the emulated robot (which stands for it).
    (["--backend", "can", "--config", str(EXAMPLE), "--emulate", "--policy", "scripted",
      "--operator", "none"], "observes the simulator's state (object poses), which the "
                             "real robot does not measure"),
])
def test_can_backend_usage_errors(extra, message, capsys):
    from robocopilot.cli import main

    assert main(["control", "--task", "pick", *extra]) == 2
    assert message in capsys.readouterr().err


def test_interfaces_are_all_virtual_or_none():
    config = load_config(EXAMPLE)
    assert not is_emulated(config)
    assert is_emulated(as_virtual(config, "x"))
    half = as_virtual(config, "x")
    mixed = type(half)(buses=(*half.buses[:-1], config.buses[-1]), base=half.base,
                       cameras=half.cameras)
    with pytest.raises(ConfigError, match="either all virtual"):
        is_emulated(mixed)


IDLE_S = 3.0  # the robot waits this long for its next command between two episodes


def test_the_emulated_robot_serves_the_console_and_stays_held_while_it_waits(stack, tmp_path):
    """Commands from the console over real HTTP: the robot is held between episodes (also
    while no command comes), an e-stop while idle keeps it SAFE, and a start is then
    refused rather than clearing the stop."""
    import threading

    import httpx
    from services import ServerThread

    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig
    from control.link.server import LinkConfig, ServerLink
    from control.operators.inputs import Button, InputBus
    from control.robot import models
    from control.session.recording import recorder_factory
    from server.models import Role

    tokens, url = stack["tokens"], stack["url"]
    outbox = tmp_path / "outbox"
    # A lenient watchdog and base feedback timeout: this test is about holding and the
    # console, and a loaded machine (pytest -n) must not stop the robot by starving the loop
    # for 100 ms, or the base emulator's thread for 200 ms (seen once in the suite).
    plant = emulated_plant(base_feedback_timeout=1.0)
    bus = InputBus()
    session = ControlSession(SimRunConfig("pick", controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=30.0))), None, None, bus,
        plant=plant)
    session.sink_factory = recorder_factory(
        outbox, models.follower(), models.leader(), plant.objects(), task="pick",
        session_id="local", operator="simulated", fps=20, cameras={}, realtime=True)
    with ServerThread(stack["settings"], stack["port"]):
        api = httpx.Client(base_url=url + "/api/v1", timeout=10,
                           headers={"Authorization": f"Bearer {tokens[Role.OPERATOR]}"})
        session_id = api.post("/sessions", json={"name": "can", "task": "pick"}).json()["id"]
        link = ServerLink(url, tokens[Role.CONTROL], "can-test", "hardware", bus, outbox,
                          LinkConfig(heartbeat_period=0.05, poll_period=0.05))
        saved: list = []
        submit = link.submit_episode
        link.submit_episode = lambda path: (saved.append(path), submit(path))[-1]
        link.start()
        stop = threading.Event()
        runs: list = []
        worker = threading.Thread(target=lambda: runs.extend(session.serve(link, stop)))
        try:
            deadline = time.monotonic() + 30
            while link.robot_id is None and time.monotonic() < deadline:
                time.sleep(0.05)
            commands = f"/robots/{link.robot_id}/commands"
            worker.start()

            def run_episode(count: int) -> None:
                api.post(commands, json={"kind": "start_episode",
                                         "payload": {"session_id": session_id}})
                end = time.monotonic() + 120
                while len(saved) < count and time.monotonic() < end:
                    time.sleep(0.1)
                assert len(saved) == count, link.last_error

            def robot_state(wanted) -> dict:
                """The robot's state as the console reads it, once ``wanted(state)``."""
                end = time.monotonic() + 10
                while True:
                    [state] = [r["state"] for r in api.get("/robots").json()
                               if r["id"] == link.robot_id]
                    if wanted(state) or time.monotonic() > end:
                        return state
                    time.sleep(0.05)

            run_episode(1)
            time.sleep(IDLE_S)  # idle between commands: the robot must be held meanwhile
            run_episode(2)
            # Held after the second episode where it left the arms: no fault, nothing to say.
            time.sleep(0.5)
            state = robot_state(lambda s: True)
            assert state["mode"] == "idle" and not state["alerts"], state
            api.post(commands, json={"kind": "estop", "payload": {}})
            end = time.monotonic() + 10
            while not session.in_safe and time.monotonic() < end:
                time.sleep(0.05)
            assert session.in_safe
            # The console hears of the stop at once, not at the next command.
            state = robot_state(lambda s: "safe: e-stop" in s["alerts"])
            assert state["mode"] == "safe" and "safe: e-stop" in state["alerts"], state
            api.post(commands, json={"kind": "start_episode",
                                     "payload": {"session_id": session_id}})
            end = time.monotonic() + 10
            while "SAFE" not in link.last_error and time.monotonic() < end:
                time.sleep(0.05)
            assert "refused: the robot is in SAFE (e-stop)" in link.last_error
            # ...and of the refusal: the robot's state still says SAFE, and why the start
            # did nothing.
            state = robot_state(lambda s: any(a.startswith("refused:") for a in s["alerts"]))
            assert state["mode"] == "safe", state
            assert any(a.startswith("refused: start_episode refused: the robot is in SAFE")
                       for a in state["alerts"]), state
            # A reset at the robot (the handle's or the 3D view's button) is reported too,
            # with what was said before it still in view.
            bus.press(Button.RESET, "viser")
            state = robot_state(lambda s: s.get("mode") == "idle")
            assert state["mode"] == "idle", state
            assert "safe: e-stop" in state["alerts"], state
            assert not session.in_safe
        finally:
            stop.set()
            worker.join(timeout=30)
            link.close(drain_seconds=20)
            assert plant.coupling is not None
            silences = [emu.snapshot(i).longest_silence
                        for emu in plant.coupling.emulators.motors.values() for i in emu.motors]
            session.close()
        assert len(runs) == 2 and all(r.saved and r.steps > 20 for r in runs), runs
        # Held while it waited for a command: 0.06 s of silence at most when this test runs
        # alone, but this process (loop, emulators, server) has been seen starved for 0.6 s
        # beside the suite's training tests, and for 1.07 s beside an experiment as well. A
        # robot left unheld would be silent for the whole idle time, and more.
        assert max(silences) < 0.8 * IDLE_S
        episodes = api.get("/episodes", params={"session_id": session_id}).json()
        assert len(episodes) == 2


def test_an_e_stop_while_an_episode_is_set_up_stops_it_until_a_reset_at_the_robot():
    """The robot is held while an episode is set up (a policy download, the recorder
    opening its files); an e-stop meanwhile must stop the robot, not be dropped with that
    hold's core. A reset at the held robot then clears it for the next episode."""
    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig
    from control.operators.inputs import Button
    from control.session import RobotInSafe

    plant = emulated_plant(base_feedback_timeout=1.0)  # a loaded machine starves it
    config = SimRunConfig("pick", episode_seconds=1.0, controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=30.0)))
    session = ControlSession(config, None, plant=plant)
    discarded: list[int] = []

    class Sink(SlowSink):
        def discard(self) -> None:
            discarded.append(self.steps)

    def stopped_while_made(seed: int, info: dict) -> Sink:
        session.bus.press(Button.ESTOP, "console")
        time.sleep(0.3)  # the held robot takes the press meanwhile
        return Sink()

    try:
        session.episode(0)  # powers the robot: from now on it is held between episodes
        session.sink_factory = stopped_while_made
        with pytest.raises(RobotInSafe, match=r"SAFE \(e-stop\)"):
            session.episode(1)
        assert discarded == [0]  # the recorder it had opened, not kept
        assert session.in_safe
        held = plant.follower.last_command
        assert held is not None and not np.any(held.kp)  # damping, no stiffness
        with pytest.raises(RobotInSafe):
            session.episode(2)  # still stopped
        session.sink_factory = None
        session.bus.press(Button.RESET, "handle")
        session.hold(lambda: True)
        assert not session.in_safe
        summary = session.episode(3)  # the reset carries over to the holds that follow
        assert summary.steps > 20 and not summary.alerts, summary
    finally:
        session.close()


def test_a_start_that_fails_half_way_lets_go_of_what_it_had_enabled():
    """A leader motor that does not answer: the start fails, naming it, and the follower's
    motors, already in motor mode, leave it again when the plant closes."""
    from control.hardware.bus import BusFault

    plant = emulated_plant(base_feedback_timeout=1.0)  # a loaded machine starves it
    assert plant.coupling is not None
    emulators = plant.coupling.emulators.motors
    emulators["right_leader"].inject(3, drop=1000)
    try:
        with pytest.raises(BusFault, match="ENTER_MOTOR_MODE"):
            plant.start()
        assert all(emulators["left_arm"].snapshot(i).enabled for i in emulators["left_arm"].motors)
    finally:
        plant.close()
    for name in ("left_arm", "right_arm", "torso", "left_leader"):
        assert not any(emulators[name].snapshot(i).enabled for i in emulators[name].motors), name


def test_a_base_gone_silent_stops_the_robot_the_buttons_still_count_and_a_reset_resumes():
    """The base's feedback stops: SAFE (its fault latched), the person's save still ends the
    episode while the base cannot be read, and once the feedback is back a reset at the
    robot brings it back for the next episode (before, the latched fault kept it in SAFE
    until the control process restarted)."""
    import threading

    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig
    from control.operators.inputs import Button

    # The feedback timeout well above a loaded host's stalls (0.2 s was outlasted beside an
    # experiment and two test processes, failing the second episode), still well before
    # the save at 2.5 s.
    plant = emulated_plant(base_feedback_timeout=0.6)
    config = SimRunConfig("pick", episode_seconds=4.0, controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=30.0)))
    session = ControlSession(config, None, plant=plant)
    assert plant.coupling is not None and plant.coupling.emulators.base is not None
    base = plant.coupling.emulators.base
    timers = [threading.Timer(1.0, base.silence),
              threading.Timer(2.5, lambda: session.bus.press(Button.SAVE, "console"))]
    try:
        for timer in timers:
            timer.start()
        summary = session.episode(0)
        # The base's watchdog (0.1 s) or its feedback timeout (0.6 s, latched) speaks first.
        assert any(a.startswith("safe: ") and "base" in a for a in summary.alerts), summary.alerts
        assert summary.sim_time < 3.5  # ended by the save, not the 4 s limit
        assert session.in_safe
        base.silence(False)
        session.bus.press(Button.RESET, "handle")
        end = time.monotonic() + 0.5
        session.hold(lambda: time.monotonic() > end)
        assert not session.in_safe
        summary = session.episode(1)
        assert summary.steps > 20 and not summary.alerts, summary
    finally:
        for timer in timers:
            timer.cancel()
        session.close()


def test_a_motor_reporting_an_error_stops_the_robot():
    """A motor's error code (here an encoder fault, byte 7 of its replies) is a fault of the
    control core, not only something the bus could tell if asked."""
    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig
    from control.hardware.mit import MotorError

    plant = emulated_plant(base_feedback_timeout=1.0)  # a loaded machine starves it
    config = SimRunConfig("pick", episode_seconds=1.5, controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=30.0)))
    session = ControlSession(config, None, plant=plant)
    assert plant.coupling is not None
    elbow = plant.coupling.emulators.motors["left_arm"]

    def encoder_fails(core, t: float) -> None:
        if t > 0.5 and core.mode.name != "SAFE":
            elbow.inject(4, error=MotorError.ENCODER)

    session.on_status = encoder_fails
    try:
        summary = session.episode(0)
        assert any(a.startswith("safe: ") and "motor error ENCODER" in a
                   for a in summary.alerts), summary.alerts
        session.on_status = None
        session.hold(lambda: True)
        assert session.in_safe  # and the hold after it damps, too
    finally:
        session.close()


def test_the_hold_after_each_episode_starts_where_it_left_the_robot_and_a_stop_stays():
    """The hold after an episode keeps the arms where the episode left them, and SAFE is
    damping only: the episode ending must not turn it into a stiff hold. From the second
    episode on, the robot is also held while the episode's parts are made; that hold, at the
    episode's start, must not be the one that holds the robot after it."""
    from control.core.controller import ControllerConfig
    from control.core.safety import SafetyConfig
    from control.operators.inputs import Button

    plant = emulated_plant(base_feedback_timeout=1.0)  # a loaded machine starves it
    config = SimRunConfig("pick", episode_seconds=2.0, controller=ControllerConfig(
        timing=Timing.at(RATE), safety=SafetyConfig(watchdog_periods=30.0)))
    session = ControlSession(config, None, plant=plant)
    starts: list[np.ndarray] = []
    try:
        for seed in (0, 1):
            starts.clear()
            session.on_status = lambda core, t: starts.append(plant.follower.state().position)
            summary = session.episode(seed)
            assert summary.steps > 20 and not summary.alerts, summary
            session.on_status = None
            end = plant.follower.state().position
            last = plant.follower.last_command
            session.hold(lambda: True)  # one held cycle after the episode
            held = plant.follower.last_command
            assert last is not None and held is not None and not session.in_safe
            # The simulated operator moved the arms, and the hold keeps them there: at the
            # episode's last command (a gripper closed on an object keeps its grip).
            assert np.max(np.abs(end - starts[0])) > 0.1
            np.testing.assert_allclose(held.position, last.position, atol=1e-9)
            np.testing.assert_allclose(held.position, end, atol=0.05)
        session.on_status = lambda core, t: (session.bus.press(Button.ESTOP, "test")
                                             if t > 0.5 and core.mode.name != "SAFE" else None)
        summary = session.episode(2)
        assert "safe: e-stop" in summary.alerts
        session.on_status = None
        session.hold(lambda: True)
        assert session.in_safe
        held = plant.follower.last_command
        assert held is not None and not np.any(held.kp)  # damping, no stiffness
    finally:
        session.close()
