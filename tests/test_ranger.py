"""Ranger Mini 2 base against its emulator on python-can's virtual bus."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from control.hardware.ranger import (
    MAX_ACKERMANN_STEER,
    BaseFault,
    Motion,
    MotionMode,
    RangerBase,
    RangerStatus,
    body_velocity,
    choose_motion,
    pack_motion,
    pack_status,
    unpack_motion,
    unpack_status,
)
from control.hardware.ranger_emulator import RangerEmulator


def eventually(predicate, timeout: float = 2.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def driving(base: RangerBase, command: tuple[float, float, float], predicate,
            timeout: float = 2.0) -> bool:
    """``eventually`` while writing ``command`` as the control loop does, every cycle (a
    command not renewed expires)."""
    def renewed() -> bool:
        base.write(*command)
        return predicate()
    return eventually(renewed, timeout)


@contextmanager
def rig(**kwargs) -> Iterator[tuple[RangerBase, RangerEmulator]]:
    channel = f"ranger-{uuid.uuid4().hex}"
    with RangerEmulator(channel) as emu, RangerBase(channel, "virtual", **kwargs) as base:
        yield base, emu


@pytest.mark.parametrize(("command", "mode"), [
    ((0.5, 0.0, 0.0), MotionMode.DUAL_ACKERMANN),
    ((0.5, 0.0, 0.3), MotionMode.DUAL_ACKERMANN),
    ((0.0, 0.0, 0.0), MotionMode.DUAL_ACKERMANN),
    ((0.3, 0.3, 0.0), MotionMode.PARALLEL),
    ((0.0, -0.4, 0.5), MotionMode.PARALLEL),
    ((0.0, 0.0, 0.7), MotionMode.SPIN),
])
def test_motion_mode_rule(command, mode):
    chosen, motion = choose_motion(*command)
    assert chosen is mode
    forward, lateral, yaw = body_velocity(chosen, motion)
    assert forward == pytest.approx(command[0], abs=1e-9)
    assert lateral == pytest.approx(command[1], abs=1e-9)
    if mode is not MotionMode.PARALLEL:  # a crab move drops the yaw rate
        assert yaw == pytest.approx(command[2], abs=1e-9)


def test_tight_turn_is_clipped_to_the_steering_limit():
    mode, motion = choose_motion(0.1, 0.0, 3.0)
    assert mode is MotionMode.DUAL_ACKERMANN and motion.steering == MAX_ACKERMANN_STEER
    assert body_velocity(mode, motion)[2] < 3.0


@given(st.floats(-32.0, 32.0), st.floats(-32.0, 32.0), st.floats(-32.0, 32.0),
       st.floats(-32.0, 32.0))
def test_motion_frame_round_trip(linear, angular, lateral, steering):
    back = unpack_motion(pack_motion(Motion(linear, angular, lateral, steering)))
    for a, b in zip((linear, angular, lateral, steering),
                    (back.linear, back.angular, back.lateral, back.steering), strict=True):
        assert b == pytest.approx(a, abs=5e-4)


def test_motion_frame_golden_big_endian():
    # 1 m/s = 1000 mm/s = 0x03E8; -0.5 rad = -500 = 0xFE0C
    assert pack_motion(Motion(1.0, 0.0, 0.0, -0.5)).hex() == "03e800000000fe0c"
    assert unpack_status(pack_status(RangerStatus(1, 1, 25.3, 0x0102))) == \
        RangerStatus(1, 1, 25.3, 0x0102)


def test_enables_can_mode_and_drives_forward():
    with rig() as (base, emu):
        assert eventually(lambda: emu.can_mode)
        assert driving(base, (0.5, 0.0, 0.0), lambda: base.read().pose[0] > 0.1)
        state = base.read()
        assert state.velocity[0] == pytest.approx(0.5, abs=1e-3)
        assert abs(state.pose[1]) < 1e-6
        assert emu.snapshot()[0][0] == pytest.approx(state.pose[0], abs=0.05)
        assert base.status.battery_voltage == pytest.approx(26.4)
        assert base.status.control_mode == 1 and base.faults() == []
        assert base.odometer_mm[0] > 0


def test_crab_and_spin_modes_reach_the_base():
    with rig() as (base, emu):
        assert driving(base, (0.0, 0.4, 0.0), lambda: base.mode is MotionMode.PARALLEL)
        assert driving(base, (0.0, 0.4, 0.0), lambda: base.read().pose[1] > 0.05)
        assert driving(base, (0.0, 0.0, 1.0), lambda: base.mode is MotionMode.SPIN)
        assert driving(base, (0.0, 0.0, 1.0), lambda: base.read().pose[2] > 0.1)
        base.stop()
        assert eventually(lambda: emu.snapshot()[1] is MotionMode.PARK)


def test_sends_at_fifty_hertz_or_more():
    with rig(rate=100.0) as (_base, emu):
        time.sleep(0.5)
        # Generous lower bound: a loaded test machine may delay the sender thread.
        assert emu.commands >= 30
    with pytest.raises(ValueError, match="50 Hz"):
        RangerBase("unused", "virtual", rate=20.0)


def test_clamps_speed_to_the_limit():
    with rig() as (base, emu):
        base.write(3.0, 0.0, 0.0)
        assert eventually(lambda: emu.snapshot()[2].linear == pytest.approx(1.5))
        with pytest.raises(ValueError):
            base.write(math.nan, 0.0, 0.0)


def test_feedback_timeout_stops_the_base_and_faults():
    with rig(feedback_timeout=0.1) as (base, emu):
        base.write(0.8, 0.0, 0.0)
        assert eventually(lambda: emu.snapshot()[2].linear == pytest.approx(0.8))
        emu.silence()
        # The base is still listening: the host's zero command reaches it and it stops.
        assert eventually(lambda: emu.snapshot()[2].linear == 0.0)
        with pytest.raises(BaseFault, match="no feedback"):
            base.read()
        base.write(0.8, 0.0, 0.0)  # latched: a new command does not restart the base
        time.sleep(0.1)
        assert emu.snapshot()[2].linear == 0.0
        emu.silence(False)
        base.clear_fault()
        base.write(0.2, 0.0, 0.0)
        assert eventually(lambda: emu.snapshot()[2].linear == pytest.approx(0.2))
        base.read()


def test_a_command_not_renewed_expires_and_the_base_stops():
    """A host that stops writing (a stalled loop, a process winding down) must not leave the
    sender repeating its last velocity: after the command timeout the base gets zero."""
    with rig(command_timeout=0.1) as (base, emu):
        assert driving(base, (0.6, 0.0, 0.0),
                       lambda: emu.snapshot()[2].linear == pytest.approx(0.6))
        stopped_writing = time.monotonic()
        assert eventually(lambda: emu.snapshot()[2].linear == 0.0)
        assert time.monotonic() - stopped_writing < 1.0
        assert base.faults() == []  # not a fault: the next write drives again
        assert driving(base, (0.3, 0.0, 0.0),
                       lambda: emu.snapshot()[2].linear == pytest.approx(0.3))


def test_a_base_that_never_answers_faults():
    channel = f"ranger-{uuid.uuid4().hex}"
    with RangerBase(channel, "virtual", feedback_timeout=0.05) as base:
        assert eventually(lambda: _faulted(base))


def _faulted(base: RangerBase) -> bool:
    try:
        base.read()
    except BaseFault:
        return True
    return False


def test_reports_estop_and_error_bits():
    with rig() as (base, emu):
        emu.set_status(RangerStatus(1, 0, 24.0, 0x0004))
        assert eventually(lambda: len(base.faults()) == 2)


def test_an_error_frame_on_the_base_bus_stops_the_base_until_a_reset():
    with rig() as (base, emu):
        assert driving(base, (0.5, 0.0, 0.0),
                       lambda: emu.snapshot()[2].linear == pytest.approx(0.5))
        with can.Bus(channel=base.channel, interface="virtual") as controller:
            # The controller restarted (after a bus-off it recovered from): drives on.
            controller.send(can.Message(arbitration_id=0x100, is_error_frame=True, dlc=8,
                                        data=bytes(8), is_extended_id=False))
            time.sleep(0.1)
            assert not _faulted(base)
            controller.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8,
                                        data=bytes(8), is_extended_id=False))
        assert eventually(lambda: _faulted(base))
        with pytest.raises(BaseFault, match=r"error frame on base bus \S+: bus-off"):
            base.read()
        # Latched: commands written meanwhile do not drive the base.
        assert driving(base, (0.5, 0.0, 0.0), lambda: emu.snapshot()[2].linear == 0.0)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            base.write(0.5, 0.0, 0.0)
            assert emu.snapshot()[2].linear == 0.0
            time.sleep(0.02)
        base.clear_fault()
        assert driving(base, (0.3, 0.0, 0.0),
                       lambda: emu.snapshot()[2].linear == pytest.approx(0.3))
        base.read()


def test_another_node_s_frames_do_not_pass_for_the_base_s_feedback():
    with rig(feedback_timeout=0.1) as (base, emu):
        assert driving(base, (0.5, 0.0, 0.0),
                       lambda: emu.snapshot()[2].linear == pytest.approx(0.5))
        emu.silence()
        with can.Bus(channel=base.channel, interface="virtual") as node:
            def chattering() -> bool:
                node.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
                return _faulted(base)
            assert eventually(chattering)
        with pytest.raises(BaseFault, match="no feedback"):
            base.read()
