"""Which error frames stop the robot: bus-off, error-passive and a transmit timeout; the
events a CAN bus recovers from by itself do not (their cost shows in the replies)."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from control.core.devices import MotorCommand
from control.hardware.bus import BusFault, MitMotorBus, MotorSpec
from control.hardware.can_errors import stopping_error
from control.hardware.emulator import EmulatedMotor, MotorEmulator
from control.hardware.mit import MotorReply, model_named, pack_reply

# Generous: the emulator's thread shares the machine with whatever else runs (a suite, an
# experiment), and these tests are about error frames, not about reply timing.
REPLY_TIMEOUT = 0.5


def _error(error_class: int, detail: int = 0) -> can.Message:
    return can.Message(arbitration_id=error_class, is_error_frame=True, dlc=8,
                       data=bytes([0, detail, 0, 0, 0, 0, 0, 0]), is_extended_id=False)


@pytest.mark.parametrize(("error_class", "detail", "why"), [
    (0x040, 0, "bus-off"),
    (0x001, 0, "transmit timeout"),
    (0x004, 0x10, "controller error-passive"),  # receive side
    (0x004, 0x20, "controller error-passive"),  # transmit side
    (0x004 | 0x040, 0x20, "bus-off"),
    (0x002, 0, None),  # lost arbitration
    (0x004, 0x04, None),  # receive counter past the warning level
    (0x004, 0x08, None),  # transmit counter past the warning level
    (0x004, 0x40, None),  # back to error-active
    (0x008, 0, None),  # a protocol violation (bit, stuff, form error)
    (0x020, 0, None),  # no acknowledgement
    (0x080, 0, None),  # bus error
    (0x100, 0, None),  # controller restarted after bus-off
])
def test_error_classes(error_class: int, detail: int, why: str | None) -> None:
    assert stopping_error(_error(error_class, detail)) == why


def test_a_recovered_event_on_a_motor_bus_is_skipped_and_bus_off_stops_it() -> None:
    channel = f"errors-{uuid.uuid4().hex}"
    motors = [EmulatedMotor(i + 1, model_named("qdd_3nm_10to1")) for i in range(2)]
    with MotorEmulator(channel, motors) as emu, \
            MitMotorBus(channel, "virtual", [MotorSpec(i + 1, "qdd_3nm_10to1", f"j{i}")
                                             for i in range(2)],
                        reply_timeout=REPLY_TIMEOUT) as bus, \
            can.Bus(channel=channel, interface="virtual") as controller:
        bus.enable()
        controller.send(_error(0x100))  # restarted: the cycle goes on, both motors answer
        time.sleep(0.01)
        bus.write(MotorCommand.damping(2, 0.5))
        state = bus.read()
        assert np.isfinite(state.position).all() and bus.stats.missing == 0
        assert bus.stats.rejected == 0  # not taken for a reply
        controller.send(_error(0x040))
        time.sleep(0.01)
        with pytest.raises(BusFault, match="bus-off"):
            bus.write(MotorCommand.damping(2, 0.5))
            bus.read()
        assert emu.snapshot(1).enabled


def test_a_recovered_event_does_not_stop_the_drain_of_late_replies() -> None:
    """A late reply queued behind a recovered event is still drained as late, not taken
    for the next cycle's answer."""
    channel = f"errors-{uuid.uuid4().hex}"
    model = model_named("qdd_3nm_10to1")
    with MotorEmulator(channel, [EmulatedMotor(1, model)]) as emu, \
            MitMotorBus(channel, "virtual", [MotorSpec(1, model, "j0")],
                        reply_timeout=REPLY_TIMEOUT) as bus, \
            can.Bus(channel=channel, interface="virtual") as controller:
        bus.enable()
        bus.write(MotorCommand.damping(1, 0.5))
        bus.read()
        controller.send(_error(0x100))
        controller.send(can.Message(arbitration_id=0, is_extended_id=False, data=pack_reply(
            MotorReply(1, 1.0, 0.0, 0.0, 40), model)))  # stale: a reply the last cycle missed
        time.sleep(0.01)
        bus.write(MotorCommand.damping(1, 0.5))
        state = bus.read()
        assert bus.stats.late == 1
        assert abs(state.position[0] - emu.snapshot(1).position) < 0.01
