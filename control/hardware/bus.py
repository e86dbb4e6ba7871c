"""One CAN bus of MIT-protocol motors as a JointDevice (control/core/devices.py).

Per control cycle ``write()`` sends every motor's command, then ``read()`` collects the
replies against a deadline. A cycle then costs the host's time before its first send plus
the bus's time, which caps four buses of eight motors well under the bus limit. A
*pipelined* bus sends what ``write()`` gave it at the next ``read()``, first thing, and
then closes the exchange before it from the replies that came before that send: the bus
works while the host computes, a cycle costs the longer of the two, and a command acts on
readings one cycle older. Replies are matched by the motor id in byte 0, never by the
arbitration id (that is the master id, often 0). A motor whose reply is missing or late
keeps its old stamp, and the reading's stamp is the oldest motor stamp, so the control
core's Watchdog faults on the first silent motor. Bus-level failures raise ``BusFault``,
which the control core turns into SAFE.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import can
import numpy as np

from control.core.devices import JointState, MotorCommand
from control.core.safety import Fault
from control.hardware.can_errors import stopping_error
from control.hardware.canframe import FrameLink, MessageLink, link_for
from control.hardware.mit import (
    CommandPacker,
    MitError,
    MotorError,
    MotorModel,
    MotorReply,
    Special,
    model_named,
    special_frame,
    unpack_reply,
)


class BusFault(RuntimeError):
    """The bus itself failed (send error, error frame, bus-off, a motor absent on enable)."""


class CalibrationError(RuntimeError):
    """A motor's configuration disagrees with what it reports, or a re-zero was refused."""


class MotorSpec(NamedTuple):
    motor_id: int
    model: MotorModel | str
    joint_name: str
    direction: int = 1  # +1 or −1: joint axis against the motor axis
    zero_offset: float = 0.0  # motor reading (rad) at the joint's zero


@dataclass
class BusStats:
    cycles: int = 0
    missing: int = 0  # replies not in by the deadline
    late: int = 0  # replies after their deadline (or duplicates), discarded as stale
    rejected: int = 0  # frames that failed to decode (wrong length, unknown id, bad error code)


class MitMotorBus:
    """The motors of one arm (or leader) on one CAN bus."""

    def __init__(self, channel: str, interface: str, motors: Iterable[MotorSpec | tuple],
                 *, master_id: int = 0, reply_timeout: float = 0.003,
                 enable_timeout: float = 0.05, calibrated: bool = True,
                 joint_limits: Mapping[str, tuple[float, float]] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wrap_bus: Callable[[can.BusABC], can.BusABC] | None = None,
                 pipelined: bool = False) -> None:
        specs = [MotorSpec(*m) for m in motors]
        ids = [s.motor_id for s in specs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate motor id on bus {channel}: {ids}")
        if any(s.direction not in (1, -1) for s in specs):
            raise ValueError("motor directions must be +1 or -1")
        self._ids = ids
        self._models = {s.motor_id: model_named(s.model) if isinstance(s.model, str) else s.model
                        for s in specs}
        self._index = {s.motor_id: i for i, s in enumerate(specs)}
        self._packer = CommandPacker([self._models[i] for i in ids])
        self._names = tuple(s.joint_name for s in specs)
        self._direction = np.array([s.direction for s in specs], float)
        self._offset = np.array([s.zero_offset for s in specs], float)
        self.channel = channel
        self.master_id = master_id
        self.reply_timeout = reply_timeout
        self.enable_timeout = enable_timeout
        self.calibrated = calibrated
        self.joint_limits = dict(joint_limits or {})
        self.stats = BusStats()
        self._clock = clock
        n = len(specs)
        # NaN until a motor first answers: the safety checks fault on non-finite readings.
        self._position = np.full(n, np.nan)
        self._velocity = np.full(n, np.nan)
        self._torque = np.full(n, np.nan)
        self._stamps = np.full(n, -np.inf)
        self._errors = [MotorError.NONE] * n
        self._pending: set[int] = set()
        self._missed: set[int] = set()
        self._deadline = 0.0
        self._deadline_wall = 0.0
        self._sent_at = -np.inf
        self.pipelined = pipelined
        self._queued: list[tuple[int, bytes]] | None = None  # pipelined: the next exchange
        # Pipelined: replies to the exchange in flight, read while closing the one before.
        self._early: list[can.Message] = []
        try:
            bus = can.Bus(channel=channel, interface=interface)
        except can.CanError as e:
            raise BusFault(f"cannot open CAN bus {interface}:{channel}: {e}") from e
        # ``wrap_bus`` puts a recorder (control.hardware.canlog.LoggedBus) between the
        # motors and the bus: it sees what is sent, which a listener on the bus does not.
        self._bus = wrap_bus(bus) if wrap_bus is not None else bus
        # A wrapper must see every frame, so only a bare bus gets the direct socket path.
        self._link = link_for(bus) if wrap_bus is None else MessageLink(self._bus)

    # JointDevice ----------------------------------------------------------------------

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    def write(self, command: MotorCommand) -> None:
        write_buses([(self, command)])

    def read(self) -> JointState:
        if self.pipelined:
            flush_buses([self])
        else:
            self._collect()
        return self.state()

    def exchange(self) -> JointState:
        """The replies to what the last ``write`` gave, waited for: the reading a pipelined
        bus's ``read`` gives only a cycle later. For a command whose answer is needed before
        going on (the first pose after a reset, a calibration reading)."""
        exchange_buses([self])
        return self.state()

    # Sequences ------------------------------------------------------------------------

    def enable(self) -> None:
        """Enter motor mode on every motor and check the replies against the joint limits.

        Never sends set-zero: re-zeroing a calibrated arm would silently move every joint's
        zero to wherever the arm happens to rest.
        """
        self._special(Special.ENTER_MOTOR_MODE, require_all=True)
        check_ranges(self.state(), self._names, self.joint_limits)

    def disable(self) -> None:
        """Leave motor mode; best effort, since it runs on shutdown and after faults."""
        self._special(Special.EXIT_MOTOR_MODE, require_all=False)

    def set_zero(self, force: bool = False) -> None:
        """Make every motor's present position its zero (calibration only)."""
        if self.calibrated and not force:
            raise CalibrationError(f"bus {self.channel} is calibrated; refusing to re-zero "
                                   "(pass force=True during calibration)")
        self._special(Special.SET_ZERO, require_all=True)

    def faults(self) -> list[Fault]:
        """Motor-reported error codes, for the control core's safety checks."""
        return [Fault("device", self.channel, f"{self._names[i]}: motor error {e.name}")
                for i, e in enumerate(self._errors) if e is not MotorError.NONE]

    def clear_fault(self) -> None:
        """Nothing latches on the host: each reply reports the motor's error code afresh."""

    def state(self) -> JointState:
        d, o = self._direction, self._offset
        return JointState(d * (self._position - o), d * self._velocity, d * self._torque,
                          float(self._stamps.min()))

    @property
    def motor_stamps(self) -> np.ndarray:
        return self._stamps.copy()

    @property
    def errors(self) -> Sequence[MotorError]:
        return tuple(self._errors)

    def close(self) -> None:
        self._bus.shutdown()

    def __enter__(self) -> MitMotorBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Internals ------------------------------------------------------------------------

    def _frames(self, command: MotorCommand) -> list[tuple[int, bytes]]:
        """A cycle's command frames, (motor id, data) in motor order; the replies still
        queued from the previous cycle are drained first (late by now)."""
        if len(command) != len(self._ids):
            raise ValueError(f"{len(command)} commands for {len(self._ids)} motors")
        if not self.pipelined:  # a pipelined bus's replies in flight are closed at the flush
            self._collect_late()
        d, o = self._direction, self._offset
        frames = self._packer.pack(d * command.position + o, d * command.velocity, command.kp,
                                   command.kd, d * command.torque)
        return list(zip(self._ids, frames, strict=True))

    def _sent(self, at: float | None = None) -> None:
        self._expect(self.reply_timeout, at)
        self.stats.cycles += 1

    def _special(self, kind: Special, require_all: bool) -> None:
        # Whatever a pipelined bus held back is stale next to a mode change.
        self._queued = None
        self.stats.late += len(self._early)
        self._early = []
        self._collect_late()
        for motor_id in self._ids:
            self._send(motor_id, special_frame(kind))
        self._expect(self.enable_timeout)
        self._collect()
        if require_all and self._missed:
            silent = sorted(self._names[self._index[i]] for i in self._missed)
            raise BusFault(f"no reply on {self.channel} to {kind.name} from {', '.join(silent)}")

    def _expect(self, timeout: float, sent_at: float | None = None) -> None:
        self._pending = set(self._ids)
        self._missed = set()
        # Replies are stamped with the time their request went out, not with their own
        # arrival, so that one silent motor leaves the reading's (minimum) stamp exactly
        # where the previous reading put it.
        self._sent_at = self._clock() if sent_at is None else sent_at
        self._deadline = self._sent_at + timeout
        # Received frames carry their arrival time on the wall clock (the kernel's, on
        # socketcan): a reply read after the deadline is on time if it arrived before it.
        self._deadline_wall = time.time() + timeout

    def _send(self, motor_id: int, data: bytes) -> None:
        try:
            self._link.send(motor_id, data)
        except can.CanError as e:
            raise BusFault(f"CAN send to motor {motor_id} on {self.channel} failed: {e}") from e

    def _recv(self, timeout: float) -> can.Message | None:
        return receive(self._link, self._bus, self.channel, timeout)

    def _collect(self) -> None:
        """The replies to the last write; the control core reads a cycle after it writes,
        so most are already queued, and only those that came after the deadline are late."""
        self._take_early()
        while self._pending:
            remaining = self._deadline - self._clock()
            msg = self._recv(max(0.0, remaining))
            if msg is None:
                if remaining <= 0:
                    break
                continue
            on_time = remaining > 0 or 0.0 < msg.timestamp <= self._deadline_wall
            self._accept(bytes(msg.data), fresh=on_time)
        self._missed = set(self._pending)
        self.stats.missing += len(self._pending)
        self._pending = set()

    def _close_exchange(self, sent_before: float) -> None:
        """Pipelined: the replies to the exchange in flight until the send at
        ``sent_before`` (wall clock) are those that came before it; the first that came
        after answers the next exchange and is kept for it."""
        self._take_early()
        while (msg := self._recv(0.0)) is not None:
            if msg.timestamp and msg.timestamp >= sent_before:
                self._early.append(msg)
                break
            self._accept(bytes(msg.data), fresh=True)
        self._missed = set(self._pending)
        self.stats.missing += len(self._pending)
        self._pending = set()

    def _take_early(self) -> None:
        """Pipelined: the replies read ahead while the exchange before was closed."""
        early, self._early = self._early, []
        for reply in early:
            self._accept(bytes(reply.data), fresh=True)

    def _collect_late(self) -> None:
        """Drain what came after the last deadline: stale by now, so counted and dropped."""
        while (msg := self._recv(0.0)) is not None:
            self._accept(bytes(msg.data), fresh=False)

    def _accept(self, data: bytes, fresh: bool) -> None:
        try:
            reply = unpack_reply(data, self._models)
        except MitError:
            self.stats.rejected += 1
            return
        # Without a sequence number a reply delayed past its own cycle's deadline but
        # arriving before the next reply of that motor is indistinguishable from it; the
        # drain at the start of each cycle catches the ones that came in between cycles.
        if not fresh or reply.motor_id not in self._pending:
            self.stats.late += 1
            return
        self._pending.discard(reply.motor_id)
        self._store(reply)

    def _store(self, reply: MotorReply) -> None:
        i = self._index[reply.motor_id]
        self._position[i] = reply.position
        self._velocity[i] = reply.velocity
        self._torque[i] = reply.torque
        self._errors[i] = reply.error
        self._stamps[i] = self._sent_at


def check_ranges(state: JointState, names: Sequence[str],
                 joint_limits: Mapping[str, tuple[float, float]]) -> None:
    """A wrong model range mis-scales every reading; off zero, it usually puts a joint
    outside its limits, which a correctly configured motor never reports at rest."""
    bad = []
    for i, name in enumerate(names):
        if name in joint_limits:
            lower, upper = joint_limits[name]
            if not lower <= state.position[i] <= upper:
                bad.append(f"{name} reads {state.position[i]:.3f} outside "
                           f"[{lower:.3f}, {upper:.3f}]")
    if bad:
        raise CalibrationError("motor reading outside joint limits (wrong motor model "
                               "range, direction or zero offset?): " + "; ".join(bad))


def receive(link: FrameLink, bus: can.BusABC, channel: str, timeout: float
            ) -> can.Message | None:
    """The next frame that is not an error frame, or None after ``timeout``; an error frame
    the bus does not recover from, or a bus gone off, is a fault."""
    while True:
        try:
            msg = link.recv(timeout)
        except can.CanError as e:
            raise BusFault(f"CAN receive on {channel} failed: {e}") from e
        if msg is None or not msg.is_error_frame:
            break
        if (why := stopping_error(msg)) is not None:
            raise BusFault(f"error frame on {channel}: {why} "
                           f"(class 0x{msg.arbitration_id:x})")
        # An event the bus recovers from (control.hardware.can_errors): skipped, not taken
        # for "nothing queued", or the drain of late replies would stop at it.
        timeout = 0.0
    if bus.state is can.BusState.ERROR:
        raise BusFault(f"bus {channel} is off")
    return msg


def write_buses(commands: Sequence[tuple[MitMotorBus, MotorCommand]]) -> None:
    """One cycle's commands to several buses, one frame per bus in turn, so that every bus
    has a frame on the wire after as many sends as there are buses, not after all the
    frames of the buses before it: the buses then finish their exchanges together. A
    pipelined bus keeps its frames for its next ``read`` (``flush_buses``).

    A bus that fails (bus-off, an error frame) does not keep the others from their
    commands: SAFE damping must still reach the arms on healthy buses, whose motors would
    go limp 25 ms later. The first fault is raised once every other bus had its frames."""
    faults: list[BusFault] = []
    now: list[tuple[MitMotorBus, list[tuple[int, bytes]] | None]] = []
    for bus, command in commands:
        try:
            frames = bus._frames(command)
        except BusFault as e:
            faults.append(e)
            frames = None
        if bus.pipelined and frames is not None:
            bus._queued = frames
        elif not bus.pipelined:
            now.append((bus, frames))
    for bus in _send_in_turn(now, faults):
        bus._sent()
    if faults:
        raise faults[0]


def flush_buses(buses: Sequence[MitMotorBus]) -> None:
    """The cycle boundary of pipelined buses: each sends the frames its last ``write`` kept,
    a frame per bus in turn, then closes the exchange before them from the replies that came
    before its first send. Buses that are not pipelined are left alone."""
    faults: list[BusFault] = []
    pipelined = [b for b in buses if b.pipelined]
    # Before any send: a reply stamped earlier cannot answer the frames about to go out.
    sent_before, sent_at = time.time(), [b._clock() for b in pipelined]
    queued: list[tuple[MitMotorBus, list[tuple[int, bytes]] | None]] = [
        (b, b._queued) for b in pipelined if b._queued is not None]
    for b in pipelined:
        b._queued = None
    sent = _send_in_turn(queued, faults)
    for bus, at in zip(pipelined, sent_at, strict=True):
        try:
            bus._close_exchange(sent_before)
        except BusFault as e:
            faults.append(e)
        if bus in sent:
            bus._sent(at)
    if faults:
        raise faults[0]


def exchange_buses(buses: Sequence[MitMotorBus]) -> None:
    """The last write's frames to every bus and their replies waited for, on any bus. A
    pipelined bus first waits out the exchange in flight: a reply to it arriving after the
    new frames went out would pass for an answer to them."""
    for bus in buses:
        if bus.pipelined:
            bus._collect()
    flush_buses(buses)
    for bus in buses:
        bus._collect()


def _send_in_turn(frames: list[tuple[MitMotorBus, list[tuple[int, bytes]] | None]],
                  faults: list[BusFault]) -> list[MitMotorBus]:
    """Frames to several buses, one per bus in turn; a bus that fails gets no more this
    cycle. The buses that sent all their frames."""
    for k in range(max((len(f) for _, f in frames if f is not None), default=0)):
        for i, (bus, bus_frames) in enumerate(frames):
            if bus_frames is not None and k < len(bus_frames):
                try:
                    bus._send(*bus_frames[k])
                except BusFault as e:
                    faults.append(e)
                    frames[i] = (bus, None)  # nothing more on a bus that failed, this cycle
    return [bus for bus, bus_frames in frames if bus_frames is not None]
