"""The whole hardware backend on the example config, switched to virtual buses + emulators."""

from __future__ import annotations

import io
import itertools
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from services import wait_while_moving

from control.core.devices import MotorCommand
from control.hardware.backend import build_devices, start_emulators
from control.hardware.canlog import CandumpWriter, Decoder, LoggedBus, parse_line
from control.hardware.config import ConfigError, as_virtual, load_config
from control.robot.description import follower, leader
from control.tasks.base import ActionLayout

EXAMPLE = Path(__file__).parent.parent / "config" / "robocopilot.example.toml"
TIMEOUT = 0.1  # generous: a loaded machine (pytest -n) must not miss deadlines by scheduling


def virtual_example(pipelined: bool | None = None):
    """The example robot on virtual buses; its buses pipelined as the file says, or not."""
    config = as_virtual(load_config(EXAMPLE), uuid.uuid4().hex)
    if pipelined is None:
        return config
    return replace(config, buses=tuple(replace(b, pipelined=pipelined) for b in config.buses))


@pytest.mark.parametrize("pipelined", [True, False])
def test_follower_leader_and_base_end_to_end(pipelined):
    config = virtual_example(pipelined)
    with start_emulators(config) as emulators:
        f, ld, base = build_devices(config, reply_timeout=TIMEOUT, enable_timeout=5 * TIMEOUT)
        try:
            assert f.joint_names == ActionLayout.for_robot(follower()).joint_names
            assert len(f.joint_names) == 17
            assert ld.joint_names == tuple(leader().actuated_joint_names)
            assert len(ld.joint_names) == 14
            f.enable()
            ld.enable()
            base.start()
            target = np.zeros(17)
            target[f.joint_names.index("left_shoulder_pitch")] = 0.3
            target[f.joint_names.index("left_gripper")] = 0.02  # m
            target[f.joint_names.index("torso_lift")] = 0.1  # m
            # Joint-space gains: N/m on the gripper and torso, which the ratio turns into
            # the motor's N·m/rad.
            kp = np.r_[np.full(14, 30.0), 3000.0, 3000.0, 20000.0]
            kd = np.r_[np.full(14, 1.0), 100.0, 100.0, 1000.0]
            command = MotorCommand.pd(target, kp, kd)
            for _ in range(200):
                f.write(command)
                ld.write(MotorCommand.damping(14, 0.1))
                state = f.read()
                lstate = ld.read()
                base.write(0.5, 0.0, 0.0)
                # A pipelined bus closes an exchange at the next read, without waiting: leave
                # the emulator threads, which share this interpreter, time to answer on a
                # loaded machine (beside the suite, 5 ms saw 53 of 6200 replies missing, 10 ms
                # saw 40).
                time.sleep(0.02 if pipelined else 0.002)
            assert np.allclose(state.position, target, atol=0.01)
            assert np.all(np.isfinite(lstate.position)) and lstate.position.shape == (14,)
            # On a loaded machine the emulator threads, which share this interpreter, send
            # some replies after their deadline (beside a training run: 86 of 6,200). That
            # is scheduling, not the protocol, and how many depends on the machine. What
            # the protocol holds to whatever the load: no reply garbled, none lost (each
            # one missed at its deadline came in later, but for the last cycle's, which
            # no read follows), and most of them in time.
            for group in (f, ld):
                s, motors = group.stats, len(group.joint_names)
                assert s.rejected == 0, s
                assert s.missing - s.late <= motors, s
                assert s.missing < 0.25 * 200 * motors, s
            # The torso drum: 0.1 m is 2 motor radians at 0.05 m/rad.
            torso = emulators.motors["torso"].snapshot(1)
            assert torso.position == pytest.approx(2.0, abs=0.1)
            wait_while_moving(lambda: base.read().pose[0] >= 0.05,
                              lambda: base.read().pose[0], "the base driving", poll=0.05)
            assert base.read().pose[0] > 0.05
            assert f.faults() == [] and base.faults() == []
        finally:
            f.close()
            ld.close()
            base.close()


@pytest.mark.parametrize("pipelined", [True, False])
def test_a_silent_motor_on_one_bus_stales_the_whole_follower(pipelined):
    config = virtual_example(pipelined)
    with start_emulators(config) as emulators:
        f, ld, base = build_devices(config, reply_timeout=TIMEOUT, enable_timeout=5 * TIMEOUT)
        try:
            f.enable()
            command = MotorCommand.damping(17, 0.5)

            def reading() -> float:
                f.write(command)
                time.sleep(0.01)  # every reply in: a pipelined read closes the exchange
                return f.read().stamp

            reading()
            stamps = [reading()]
            emulators.motors["right_arm"].inject(3, drop=2)
            stamps += [reading() for _ in range(4)]
            # The reading's stamp stops at that motor's last reply: the control core's
            # Watchdog sees no progress although the other 16 motors answered. In order,
            # the two readings after the last full one hold its stamp; pipelined, each
            # reading is one exchange older, and the hold comes one reading later. (Each
            # bus stamps its own send, microseconds apart: progress is a cycle's worth.)
            moved = [b - a > 0.005 for a, b in itertools.pairwise(stamps)]
            assert moved.count(False) >= 2 and moved[-1], stamps
            assert f.stats.missing >= 2
        finally:
            f.close()
            ld.close()
            base.close()


def test_can_log_of_the_backend_decodes():
    config = virtual_example()
    stream = io.StringIO()
    writer = CandumpWriter(stream)
    with start_emulators(config):
        f, ld, base = build_devices(config, reply_timeout=TIMEOUT, enable_timeout=5 * TIMEOUT,
                                    wrap=lambda bus, name: LoggedBus(bus, writer, name))
        try:
            f.enable()
            f.write(MotorCommand.damping(17, 0.5))
            f.read()
            time.sleep(0.05)
            f.read()  # where a pipelined bus closes the exchange
        finally:
            f.close()
            ld.close()
            base.close()
    lines = stream.getvalue().splitlines()
    # Enter motor mode + one command cycle, out and back, on the three follower buses.
    assert len(lines) == 4 * 17
    names = {b.name: b for b in config.buses}
    decoder = Decoder({name: Decoder.for_config(config)._channels[b.channel]
                       for name, b in names.items()})
    kinds = [decoder.decode(parse_line(line))["kind"] for line in lines]
    assert kinds.count("special") == 17 and kinds.count("command") == 17
    assert kinds.count("reply") == 34


def test_emulators_need_virtual_interfaces():
    with pytest.raises(ConfigError, match=r"bus\[left_arm\]\.interface"):
        start_emulators(load_config(EXAMPLE))
