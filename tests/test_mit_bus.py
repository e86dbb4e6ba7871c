"""MitMotorBus against MotorEmulator, no mocks, no hardware: every test built on ``rig`` runs
on python-can's virtual bus and again on unixcan, where the bus and the emulator take their
sockets directly (control.hardware.canframe), as they would on socketcan."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can
import numpy as np
import pytest

from control.core.devices import MotorCommand
from control.core.safety import SafetyConfig, Watchdog
from control.hardware.bus import (
    BusFault,
    CalibrationError,
    MitMotorBus,
    MotorSpec,
    flush_buses,
    write_buses,
)
from control.hardware.emulator import EmulatedMotor, MotorEmulator
from control.hardware.mit import (
    MitCommand,
    MotorError,
    model_from_config,
    model_named,
    pack_command,
)

# One follower arm, shoulder to gripper (DESIGN §4).
ARM = ["qdd_20nm_9to1"] * 2 + ["qdd_12nm_40to1"] * 2 + ["qdd_3nm_10to1"] * 4
NAMES = [f"j{i}" for i in range(1, 8)] + ["gripper"]
# Generous so that a loaded machine (pytest -n, a training run beside it) never misses a
# deadline by scheduling alone (CI saw 0.25 s missed); the deadline logic is the same at
# the 3 ms default, and a cycle whose replies are all in returns at once.
TIMEOUT = 1.0


@pytest.fixture(params=["virtual", "unixcan"])
def interface(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def far_side(interface: str) -> dict[str, str] | None:
    """The emulator's node options on ``interface``."""
    return {"node": "device"} if interface == "unixcan" else None


def arm_specs() -> list[MotorSpec]:
    return [MotorSpec(i + 1, m, n) for i, (m, n) in enumerate(zip(ARM, NAMES, strict=True))]


def eventually(predicate, timeout: float = 1.0) -> bool:
    """The emulator runs on its own thread: wait for it rather than for a fixed time."""
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.001)
    return True


@contextmanager
def rig(interface: str, specs: list[MotorSpec] | None = None,
        motors: list[EmulatedMotor] | None = None,
        **bus_kwargs) -> Iterator[tuple[MitMotorBus, MotorEmulator]]:
    channel = f"mit-{uuid.uuid4().hex}"
    specs = specs or arm_specs()
    motors = motors or [EmulatedMotor(i + 1, model_named(m)) for i, m in enumerate(ARM)]
    bus_kwargs.setdefault("reply_timeout", TIMEOUT)
    bus_kwargs.setdefault("enable_timeout", 5 * TIMEOUT)
    bitrate = bus_kwargs.pop("emulator_bitrate", None)
    physics = bus_kwargs.pop("physics", None)
    with MotorEmulator(channel, motors, bitrate=bitrate, physics=physics, interface=interface,
                       bus_options=far_side(interface)) as emu, \
            MitMotorBus(channel, interface, specs, **bus_kwargs) as bus:
        yield bus, emu


def answers_counted(emu: MotorEmulator, motors: int = 8):
    """From now on, ``replied(n)`` waits until the emulator has answered ``n`` exchanges of
    all ``motors``: a pipelined read closes the exchange before with the replies already in,
    and an emulator thread descheduled on a busy machine outlasts any guessed sleep."""
    answered = emu.replies_sent

    def replied(exchanges: int) -> bool:
        return eventually(lambda: emu.replies_sent >= answered + motors * exchanges, 10.0)

    return replied


def cycle(bus: MitMotorBus, command: MotorCommand):
    bus.write(command)
    return bus.read()


def test_enable_command_read_eight_motors(interface: str):
    specs = arm_specs()
    specs[1] = specs[1]._replace(direction=-1)
    specs[2] = specs[2]._replace(zero_offset=0.1)
    with rig(interface, specs) as (bus, emu):
        assert bus.joint_names == tuple(NAMES)
        bus.enable()
        first = bus.state()
        assert np.allclose(first.position, [0, 0, -0.1, 0, 0, 0, 0, 0], atol=1e-3)
        target = np.full(8, 0.3)
        command = MotorCommand.pd(target, kp=np.full(8, 20.0), kd=np.full(8, 1.0))
        for _ in range(150):
            state = cycle(bus, command)
            time.sleep(0.002)
        assert state.stamp > first.stamp
        assert np.allclose(state.position, target, atol=0.03)
        # A reply the emulator's thread could not send within the deadline on a loaded machine (the
        # browser tests beside this one) is scheduling, not protocol: a few in 1200.
        assert bus.stats.cycles == 150 and bus.stats.missing <= 6
        # Direction and zero offset are applied on the way out and on the way back.
        assert emu.snapshot(2).position == pytest.approx(-0.3, abs=0.03)
        assert emu.snapshot(3).position == pytest.approx(0.4, abs=0.03)


def test_emulator_watchdog_zeroes_gains_after_25ms_of_silence(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        cycle(bus, MotorCommand.pd(np.zeros(8), kp=np.full(8, 20.0), kd=np.full(8, 1.0),
                                   torque=np.full(8, 0.5)))
        time.sleep(0.005)
        assert emu.snapshot(1).command.kp == pytest.approx(20.0, abs=0.2)
        time.sleep(0.04)
        m = emu.snapshot(1)
        assert m.watchdog_tripped
        assert (m.command.kp, m.command.kd, m.command.torque) == (0.0, 0.0, 0.0)
        assert m.applied_torque == 0.0
        # The next command restores control.
        cycle(bus, MotorCommand.pd(np.zeros(8), kp=np.full(8, 20.0), kd=np.full(8, 1.0)))
        assert not emu.snapshot(1).watchdog_tripped


def test_dropped_replies_are_counted_and_leave_the_stamp_stale(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        command = MotorCommand.damping(8, 1.0)
        before = cycle(bus, command)
        watchdog = Watchdog("arm", period=0.005, config=SafetyConfig())
        assert watchdog.check(before.stamp, now=0.0) is None
        emu.inject(3, drop=2)
        stamps = bus.motor_stamps
        for k in (1, 2):
            state = cycle(bus, command)
            assert bus.stats.missing == k
            assert bus.motor_stamps[2] == stamps[2]
            assert state.stamp == stamps[2]
        assert watchdog.check(state.stamp, now=0.01) is not None
        state = cycle(bus, command)
        assert state.stamp > stamps[2]
        assert watchdog.check(state.stamp, now=0.011) is None


def test_corrupted_reply_is_rejected_and_counted(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        command = MotorCommand.damping(8, 1.0)
        cycle(bus, command)
        stamps = bus.motor_stamps
        emu.inject(4, corrupt=1)
        cycle(bus, command)
        assert bus.stats.rejected == 1
        assert bus.stats.missing == 1
        assert bus.motor_stamps[3] == stamps[3]
        assert np.all(np.delete(bus.motor_stamps, 3) > np.delete(stamps, 3))


def test_delayed_reply_is_missing_then_counted_late(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        emu.inject(2, delay=3 * TIMEOUT)
        command = MotorCommand.damping(8, 1.0)
        cycle(bus, command)
        assert bus.stats.missing == 1
        emu.inject(2, delay=0.0)
        time.sleep(3 * TIMEOUT)
        cycle(bus, command)
        assert bus.stats.late == 1
        assert bus.stats.missing == 1


def test_motor_error_code_surfaces_as_a_fault(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        assert bus.faults() == []
        emu.inject(5, error=MotorError.OVER_TEMPERATURE)
        cycle(bus, MotorCommand.damping(8, 1.0))
        assert bus.errors[4] is MotorError.OVER_TEMPERATURE
        (fault,) = bus.faults()
        assert fault.kind == "device" and "j5" in fault.detail
        assert "OVER_TEMPERATURE" in fault.detail


def test_set_zero_rezeros_and_enable_never_does(interface: str):
    motors = [EmulatedMotor(i + 1, model_named(m), angle=1.0) for i, m in enumerate(ARM)]
    with rig(interface, motors=motors) as (bus, emu):
        bus.enable()
        assert emu.snapshot(1).zero == 0.0
        assert bus.state().position[0] == pytest.approx(1.0, abs=1e-3)
        with pytest.raises(CalibrationError, match="refusing to re-zero"):
            bus.set_zero()
        bus.set_zero(force=True)
        assert bus.state().position[0] == pytest.approx(0.0, abs=1e-3)
        assert emu.snapshot(1).zero == pytest.approx(1.0)


def test_uncalibrated_bus_may_zero_without_force(interface: str):
    motors = [EmulatedMotor(i + 1, model_named(m), angle=-0.5) for i, m in enumerate(ARM)]
    with rig(interface, motors=motors, calibrated=False) as (bus, _):
        bus.enable()
        bus.set_zero()
        assert np.allclose(bus.state().position, 0.0, atol=1e-3)


def test_wrong_model_range_is_detected_on_enable(interface: str):
    # The motor is an AK80-9 (P ±12.5 rad) resting at 1 rad; the config claims a ±95.5 rad
    # firmware: raw 35389 decodes as 35389·191/65535 − 95.5 ≈ 7.64 rad.
    wrong = model_from_config({"name": "ak10-9-old", "base": "ak80-9",
                               "position": [-95.5, 95.5]})
    specs = [MotorSpec(1, wrong, "j1")]
    motors = [EmulatedMotor(1, model_named("ak80-9"), angle=1.0)]
    with rig(interface, specs, motors, joint_limits={"j1": (-2.6, 2.6)}) as (bus, _), \
            pytest.raises(CalibrationError, match=r"j1 reads 7\.6\d* outside"):
        bus.enable()


def test_error_frame_raises_bus_fault(interface: str):
    with rig(interface) as (bus, emu):
        bus.enable()
        emu.send_error_frame()
        time.sleep(0.01)
        with pytest.raises(BusFault, match="bus-off"):
            cycle(bus, MotorCommand.damping(8, 1.0))


def test_can_operation_error_raises_bus_fault(interface: str):
    with rig(interface) as (bus, _):
        bus.enable()
        bus.close()
        with pytest.raises(BusFault, match="failed"):
            bus.write(MotorCommand.damping(8, 1.0))


def test_enable_fails_when_a_motor_is_absent(interface: str):
    specs = [MotorSpec(1, "ak80-9", "j1"), MotorSpec(9, "ak80-9", "j2")]
    motors = [EmulatedMotor(1, model_named("ak80-9"))]
    with rig(interface, specs, motors) as (bus, _), \
            pytest.raises(BusFault, match="ENTER_MOTOR_MODE from j2"):
        bus.enable()


def test_timing_model_serializes_the_bus(interface: str):
    # 8 × (111 + 95) bit times at 1 Mbit/s = 1.648 ms before the last reply can arrive.
    with rig(interface, emulator_bitrate=1e6) as (bus, _):
        bus.enable()
        command = MotorCommand.damping(8, 1.0)
        for _ in range(5):
            start = time.monotonic()
            cycle(bus, command)
            assert time.monotonic() - start >= 8 * 206e-6
        assert bus.stats.missing == 0


def test_timing_model_starts_when_the_frame_was_sent():
    """The bus carries a frame from the moment the host sent it: an emulator thread that
    gets to the frame late (another thread held the interpreter) must not add its own
    delay to the modelled bus time. At 10 kbit/s one exchange takes (111 + 111) bits =
    22.2 ms."""
    channel = f"mit-{uuid.uuid4().hex}"
    model = model_named("ak80-9")
    frame = pack_command(MitCommand(0.0, 0.0, 0.0, 0.0, 0.0), model)
    with MotorEmulator(channel, [EmulatedMotor(1, model)], bitrate=10_000), \
            can.Bus(channel=channel, interface="virtual", preserve_timestamps=True) as host:
        def exchange(sent_ago: float) -> float:
            start = time.monotonic()
            host.send(can.Message(arbitration_id=1, data=frame, is_extended_id=False,
                                  timestamp=time.time() - sent_ago))
            assert host.recv(timeout=1.0) is not None
            return time.monotonic() - start

        assert exchange(0.0) >= 0.0222 - 1e-3  # a frame sent now: the whole bus time
        time.sleep(0.3)
        # One sent 0.2 s ago, when the bus was already free again, was answered long ago.
        assert exchange(0.2) < 0.015


class _SendOrder:
    """A bus wrapper that notes which bus each frame went out on, in order."""

    def __init__(self, bus: can.BusABC, name: str, order: list[tuple[str, int]]) -> None:
        self._bus, self._name, self._order = bus, name, order

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._order.append((self._name, msg.arbitration_id))
        self._bus.send(msg, timeout)

    def __getattr__(self, name: str):
        return getattr(self._bus, name)


@contextmanager
def three_buses(interface: str, order: list[tuple[str, int]], pipelined: bool = False,
                wrapper: type[_SendOrder] = _SendOrder
                ) -> Iterator[tuple[list[MitMotorBus], dict[str, _SendOrder]]]:
    """Buses a, b and c of the 8-motor arm, enabled, each send noted in ``order``; the
    wrappers by bus name."""
    channels = {n: f"mit-{n}-{uuid.uuid4().hex}" for n in "abc"}
    emulators = [MotorEmulator(channels[n], [EmulatedMotor(i + 1, model_named(m))
                                            for i, m in enumerate(ARM)],
                               interface=interface, bus_options=far_side(interface))
                 for n in "abc"]
    wrappers: dict[str, _SendOrder] = {}

    def wrap(b: can.BusABC, n: str) -> _SendOrder:
        wrappers[n] = wrapper(b, n, order)
        return wrappers[n]

    buses = [MitMotorBus(channels[n], interface, arm_specs(), reply_timeout=TIMEOUT,
                         enable_timeout=5 * TIMEOUT, pipelined=pipelined,
                         wrap_bus=lambda b, n=n: wrap(b, n)) for n in "abc"]
    for e in emulators:
        e.start()
    try:
        for b in buses:
            b.enable()
        order.clear()
        yield buses, wrappers
    finally:
        for b in buses:
            b.close()
        for e in emulators:
            e.stop()


def test_write_buses_puts_a_frame_on_every_bus_in_turn(interface: str):
    """Three buses of 8 motors: every bus has its first frame out within the first three
    sends, instead of the third waiting for the first two buses' sixteen."""
    order: list[tuple[str, int]] = []
    with three_buses(interface, order) as (buses, _):
        write_buses([(b, MotorCommand.damping(8, 0.5)) for b in buses])
        assert order == [(n, i) for i in range(1, 9) for n in "abc"]
        states = [b.read() for b in buses]
        assert all(b.stats.cycles == 1 and b.stats.missing == 0 for b in buses)
        assert all(np.all(np.isfinite(s.position)) for s in states)



class _GoesBusOff(_SendOrder):
    """A bus whose controller goes bus-off when told: every send fails from then on."""

    off = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.off:
            raise can.CanOperationError("Transmit buffer full / bus-off")
        super().send(msg, timeout)


def test_a_failing_bus_does_not_keep_the_others_from_their_commands(interface: str):
    """The middle one of three buses goes bus-off: the other two still get all eight
    commands (SAFE damping reaching the healthy arms), and the fault is raised after."""
    order: list[tuple[str, int]] = []
    with three_buses(interface, order, wrapper=_GoesBusOff) as (buses, wrappers):
        middle = wrappers["b"]
        assert isinstance(middle, _GoesBusOff)
        middle.off = True
        with pytest.raises(BusFault, match=r"motor 1 on mit-b-.* failed"):
            write_buses([(b, MotorCommand.damping(8, 0.5)) for b in buses])
        assert order == [(n, i) for i in range(1, 9) for n in ("a", "c")]
        states = [buses[0].read(), buses[2].read()]
        assert all(np.all(np.isfinite(s.position)) for s in states)
        assert buses[0].stats.missing == buses[2].stats.missing == 0



def test_physics_callback_sees_clamped_control_torque(interface: str):
    torques: dict[int, float] = {}

    def held_still(applied, dt):
        torques.update(applied)
        return {i: (0.0, 0.0) for i in applied}

    with rig(interface, physics=held_still) as (bus, _):
        bus.enable()
        state = cycle(bus, MotorCommand.pd(np.full(8, 0.1), kp=np.full(8, 100.0), kd=np.zeros(8)))
        # kp·(p − q) = 100 · 0.1 = 10 N·m (less 0.03 for p's quantization); the 3 N·m
        # modules clamp to their ±3.75 range.
        expected = [10.0] * 4 + [3.75] * 4
        assert state.torque == pytest.approx(expected, abs=0.05)
        assert eventually(lambda: [torques.get(i) for i in range(1, 9)]
                          == pytest.approx(expected, abs=0.05))


def test_replies_read_after_the_deadline_count_as_on_time_if_they_came_before_it(interface: str):
    """The control core reads a cycle after it writes: at a slow loop the deadline has
    passed by then, but replies that were already queued were on time, not late."""
    # The deadline is wide enough that a loaded machine still replies inside it (lateness is
    # the next test's subject); the reads come well after it.
    with rig(interface, reply_timeout=0.2) as (bus, emu):
        bus.enable()
        command = MotorCommand.damping(8, 0.5)
        for _ in range(3):
            bus.write(command)
            assert eventually(lambda: all(emu.snapshot(i + 1).last_command is not None
                                          for i in range(8)))
            time.sleep(0.3)  # past the deadline: the replies wait in the queue
            state = bus.read()
        assert bus.stats.missing == 0 and bus.stats.late == 0
        assert np.all(np.isfinite(state.position))


def test_a_reply_that_comes_after_the_deadline_is_late_even_when_read_later(interface: str):
    # Margins of several hundred milliseconds: the seven prompt replies are in by the
    # deadline even on a loaded machine, and the delayed one is surely after it.
    with rig(interface, reply_timeout=0.2) as (bus, emu):
        bus.enable()
        emu.inject(3, delay=0.6)
        bus.write(MotorCommand.damping(8, 0.5))
        time.sleep(0.9)  # the delayed reply is queued by now, but it came after the deadline
        bus.read()
        assert bus.stats.missing == 1 and bus.stats.late == 1


def test_a_pipelined_bus_sends_at_the_next_read_and_reads_the_exchange_before(interface: str):
    """``write`` keeps the commands; the next ``read`` sends them first thing and returns the
    replies to the exchange before, stamped with that exchange's send: the bus works while
    the host computes, and a reading is one cycle older."""
    # A deadline far above any scheduling delay: this test is about which exchange a read
    # returns, and an emulator thread descheduled for 0.1 s on a busy machine is not a fault.
    with rig(interface, pipelined=True, emulator_bitrate=1e6, reply_timeout=1.0) as (bus, emu):
        bus.enable()
        bus.write(MotorCommand.pd(np.full(8, 0.3), kp=np.full(8, 2.0), kd=np.full(8, 0.1)))
        time.sleep(0.05)
        assert all(c is not None and c.kp == 0.0 for c, _ in emu.commands().values())
        replied = answers_counted(emu)

        flushed = time.monotonic()
        bus.read()
        assert eventually(lambda: all(c is not None and c.kp > 1.9
                                      for c, _ in emu.commands().values()))
        assert replied(1)
        read = time.monotonic()
        state = bus.read()  # nothing kept: this read only closes the exchange sent above
        assert flushed <= state.stamp < read
        assert np.all(np.isfinite(state.position))
        for sent in range(1, 21):
            bus.write(MotorCommand.damping(8, 0.5))
            assert replied(sent)
            bus.read()
        assert (bus.stats.cycles, bus.stats.missing, bus.stats.late) == (21, 0, 0)


@pytest.mark.parametrize("pipelined", [False, True])
def test_exchange_waits_for_the_replies_to_the_last_write(interface: str, pipelined: bool):
    """``exchange`` answers the write just made on either kind of bus, where a pipelined
    bus's ``read`` gives the exchange before it: what a reset's first pose needs."""
    with rig(interface, pipelined=pipelined, emulator_bitrate=1e6) as (bus, emu):
        bus.enable()
        replied = answers_counted(emu)
        for sent in range(3):
            bus.write(MotorCommand.damping(8, 0.5))
            assert replied(sent)  # the exchange a pipelined read closes is all in
            bus.read()
        before = time.monotonic()
        bus.write(MotorCommand.pd(np.full(8, 0.3), kp=np.full(8, 2.0), kd=np.full(8, 0.1)))
        state = bus.exchange()
        assert state.stamp >= before  # every motor answered the frames sent just now
        assert all(c is not None and c.kp > 1.9 for c, _ in emu.commands().values())
        time.sleep(0.01)
        bus.write(MotorCommand.damping(8, 0.5))
        bus.read()  # nothing of the exchange above is left to take for a later one
        assert (bus.stats.missing, bus.stats.late) == (0, 0)


def test_a_pipelined_bus_drops_what_it_kept_when_it_leaves_motor_mode(interface: str):
    with rig(interface, pipelined=True) as (bus, emu):
        bus.enable()
        entered = emu.snapshot(1).last_command
        bus.write(MotorCommand.pd(np.full(8, 0.3), kp=np.full(8, 2.0), kd=np.full(8, 0.1)))
        bus.disable()
        bus.read()
        time.sleep(0.05)
        assert emu.snapshot(1).last_command == entered  # no command frame after the enable
        assert all(c is None for c, _ in emu.commands().values())


def test_pipelined_buses_send_at_the_flush_a_frame_per_bus_in_turn():
    """Three pipelined buses: nothing goes out at ``write``; ``flush_buses`` (a joint
    group's read) sends every bus's frames in turn, as ``write_buses`` does in order."""
    order: list[tuple[str, int]] = []
    with three_buses("virtual", order, pipelined=True) as (buses, _):
        write_buses([(b, MotorCommand.damping(8, 0.5)) for b in buses])
        assert order == []
        flush_buses(buses)
        assert order == [(n, i) for i in range(1, 9) for n in "abc"]
        time.sleep(0.05)
        flush_buses(buses)
        assert all((b.stats.cycles, b.stats.missing) == (1, 0) for b in buses)
        assert all(np.all(np.isfinite(b.state().position)) for b in buses)
