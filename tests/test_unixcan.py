"""unixcan (a CAN channel between processes), the socket path of a bus's frames, and the
emulators served by one thread: the codec against python-can's socketcan codec, the
channel's faults, and a motor bus against emulators in a process of their own."""

from __future__ import annotations

import multiprocessing as mp
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
from hypothesis import given
from hypothesis import strategies as st

from control.core.devices import MotorCommand
from control.hardware.bus import BusFault, MitMotorBus, MotorSpec
from control.hardware.canframe import ERR_FLAG, RTR_FLAG, decode, encode, encode_message
from control.hardware.emulator import EmulatedMotor, EmulatorGroup, MotorEmulator
from control.hardware.mit import MotorError, model_named

MODEL = "ak80-9"


def channel() -> str:
    return f"test-{uuid.uuid4().hex}"


@contextmanager
def pair(name: str | None = None, **host_options) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    name = name or channel()
    with can.Bus(interface="unixcan", channel=name, node="device") as device, \
            can.Bus(interface="unixcan", channel=name, **host_options) as host:
        yield host, device


frames = st.builds(
    lambda extended, ident, data, remote, error: can.Message(
        arbitration_id=ident & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
        data=None if remote else data, dlc=len(data), is_remote_frame=remote,
        is_error_frame=error and not remote),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.booleans(),
    st.booleans())


@given(frames)
def test_frames_read_the_same_through_python_cans_socketcan_codec_and_this_one(msg):
    """Interop with socketcan's struct can_frame both ways: what this codec writes, python-can
    reads as sent, and what python-can writes, this codec reads back as the same frame."""
    can_id, length, _, data = dissect_can_frame(encode_message(msg))
    flags = (0x80000000 if msg.is_extended_id else 0) | (RTR_FLAG if msg.is_remote_frame
                                                         else 0) | (ERR_FLAG if
                                                                    msg.is_error_frame else 0)
    assert can_id == msg.arbitration_id | flags and length == msg.dlc
    if not msg.is_remote_frame:
        assert data[:length] == bytes(msg.data)
    back = decode(build_can_frame(msg), 12.5, "c")
    assert back.equals(msg, timestamp_delta=None, check_channel=False)
    assert back.timestamp == 12.5 and back.channel == "c"


def test_a_frame_of_the_wrong_size_or_payload_is_refused():
    with pytest.raises(can.CanOperationError, match="16 bytes, got 9"):
        decode(bytes(9), 0.0)
    with pytest.raises(ValueError, match="at most 8 bytes"):
        encode(1, bytes(9))


def test_frames_cross_both_ways_stamped_by_the_kernel_as_they_were_sent():
    with pair() as (host, device):
        before = time.time()
        host.send(can.Message(arbitration_id=0x12, data=b"\x01\x02\x03", is_extended_id=False))
        got = device.recv(1.0)
        assert got is not None and got.arbitration_id == 0x12 and got.data == b"\x01\x02\x03"
        assert before <= got.timestamp <= time.time()
        device.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8),
                                is_extended_id=False))
        device.send(can.Message(arbitration_id=0x1ABCDEF, is_remote_frame=True, dlc=6))
        error, remote = host.recv(1.0), host.recv(1.0)
        assert error is not None and error.is_error_frame and error.arbitration_id == 0x40
        assert remote is not None and remote.is_remote_frame and remote.dlc == 6
        assert remote.is_extended_id and remote.arbitration_id == 0x1ABCDEF
        start = time.monotonic()
        assert host.recv(0.05) is None
        assert time.monotonic() - start >= 0.04


def test_a_frame_with_no_other_node_is_not_acknowledged_and_a_node_that_comes_back_is_found():
    name = channel()
    with can.Bus(interface="unixcan", channel=name) as host:
        with pytest.raises(can.CanOperationError, match="no other node"):
            host.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
        for _ in range(2):  # a device that comes, goes and comes again
            with can.Bus(interface="unixcan", channel=name, node="device") as device:
                host.send(can.Message(arbitration_id=2, data=b"\x07", is_extended_id=False))
                got = device.recv(1.0)
                assert got is not None and got.data == b"\x07"
            with pytest.raises(can.CanOperationError, match="no other node"):
                host.send(can.Message(arbitration_id=3, data=b"", is_extended_id=False))


def test_a_node_taken_twice_or_unknown_is_refused_clearly():
    name = channel()
    with can.Bus(interface="unixcan", channel=name, node="device"), \
            pytest.raises(can.CanInitializationError, match="already has a device node"):
        can.Bus(interface="unixcan", channel=name, node="device")
    with pytest.raises(can.CanInitializationError, match="node must be one of host, device"):
        can.Bus(interface="unixcan", channel=name, node="motor")
    with pytest.raises(can.CanInitializationError, match="needs a channel name"):
        can.Bus(interface="unixcan", channel="")


def test_a_node_that_does_not_read_makes_the_sender_fail_and_loses_nothing_before_that():
    with pair(send_timeout=0.05) as (host, device):
        # Once the nodes have heard each other, each is bounded by its buffers.
        host.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
        assert device.recv(1.0) is not None
        sent = 0
        with pytest.raises(can.CanOperationError, match="stayed full"):
            while True:
                host.send(can.Message(arbitration_id=sent % 0x7FF, is_extended_id=False,
                                      data=sent.to_bytes(4, "big")))
                sent += 1
        assert sent >= 100  # buffers of hundreds of frames, as socketcan's
        received = []
        while (msg := device.recv(0.0)) is not None:
            received.append(int.from_bytes(msg.data, "big"))
        assert received == list(range(sent))
        host.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert device.recv(1.0) is not None


def arm(n: int = 8) -> list[MotorSpec]:
    return [MotorSpec(i + 1, MODEL, f"j{i + 1}") for i in range(n)]


def emulators(names: list[str], bitrate: float | None = None) -> list[MotorEmulator]:
    return [MotorEmulator(name, [EmulatedMotor(i + 1, model_named(MODEL)) for i in range(8)],
                          interface="unixcan", bus_options={"node": "device"},
                          bitrate=bitrate) for name in names]


def test_one_thread_serves_three_buses_with_their_timing_and_faults_apart():
    names = [channel() for _ in range(3)]
    with EmulatorGroup(emulators(names, bitrate=1e6)) as group:
        buses = [MitMotorBus(n, "unixcan", arm(), reply_timeout=0.1, enable_timeout=0.5)
                 for n in names]
        try:
            for b in buses:
                b.enable()
            group.emulators[1].inject(3, drop=1, error=MotorError.OVER_TEMPERATURE)
            command = MotorCommand.pd(np.full(8, 0.2), kp=np.full(8, 5.0), kd=np.full(8, 0.1))
            for _ in range(5):
                start = time.monotonic()
                for b in buses:
                    b.write(command)
                states = [b.read() for b in buses]
                # Three buses in parallel: the cycle is one bus's time, not three.
                assert time.monotonic() - start >= 8 * 206e-6
            assert [b.stats.missing for b in buses] == [0, 1, 0]
            assert [len(b.faults()) for b in buses] == [0, 1, 0]
            assert all(np.all(np.isfinite(s.position)) for s in states)
            held = group.emulators[2].snapshot(5)
            assert held.enabled and held.command.kp == pytest.approx(5.0, abs=0.15)  # 12-bit kp
            assert group.cpu_seconds() > 0
        finally:
            for b in buses:
                b.close()


def test_a_group_needs_buses_it_can_wait_on():
    emulator = MotorEmulator(channel(), [EmulatedMotor(1, model_named(MODEL))])
    try:
        with pytest.raises(ValueError, match="file descriptor"):
            EmulatorGroup([emulator])
    finally:
        emulator.stop()


def serve(names: list[str], conn: Connection) -> None:
    with EmulatorGroup(emulators(names, bitrate=1e6)):
        conn.send("ready")
        conn.recv()


def test_a_bus_against_motors_in_another_process_faults_when_they_go():
    """The motors' side in a process of its own (as in benchmarks/can_bus.py): cycles work
    across processes, and when that process dies the next command is a bus fault (the
    control core's SAFE), not a silent loss."""
    name = channel()
    conn, child = mp.get_context("fork").Pipe()
    process = mp.get_context("fork").Process(target=serve, args=([name], child), daemon=True)
    process.start()
    try:
        assert conn.poll(10.0) and conn.recv() == "ready"
        with MitMotorBus(name, "unixcan", arm(), reply_timeout=0.1, enable_timeout=0.5) as bus:
            bus.enable()
            for _ in range(10):
                bus.write(MotorCommand.damping(8, 0.5))
                state = bus.read()
            assert bus.stats.missing == 0 and np.all(np.isfinite(state.position))
            process.kill()
            process.join(5.0)
            with pytest.raises(BusFault, match="no other node"):
                bus.write(MotorCommand.damping(8, 0.5))
    finally:
        process.kill()
