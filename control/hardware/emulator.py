"""Emulated MIT-protocol motors on the far side of a python-can bus.

Behaves like the firmware as the host sees it: one reply per received frame, motor mode
on/off, set zero, the ~25 ms command watchdog, the MIT control law clamped to the model,
an optional 1 Mbit/s bus timing model and injectable faults. The physics is a per-motor
inertia + damping by default, or a callback so that a simulator can stand behind it.
"""

from __future__ import annotations

import heapq
import select
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import can

from control.hardware.canframe import link_for
from control.hardware.mit import (
    MitCommand,
    MitError,
    MotorError,
    MotorModel,
    MotorReply,
    Special,
    frame_bits,
    pack_reply,
    special_kind,
    unpack_command,
)

WATCHDOG_S = 0.025
# With the built-in physics nothing needs the emulator between frames: it catches its
# physics up when a frame comes, a reply falls due or someone looks. Waking every step
# instead cost four emulators half a core of the interpreter the host shares with them.
# The wake-up below only bounds how long ``stop`` waits.
IDLE_WAKE_S = 0.05
_IDLE = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)

# Physics callback: applied torque per motor id and a time step in, the new absolute
# (position, velocity) per motor id out, in the motors' own frames; or (position, velocity,
# torque) where a simulator applies the control law itself and knows the torque it applied.
Physics = Callable[[Mapping[int, float], float],
                   Mapping[int, tuple[float, float] | tuple[float, float, float]]]


@dataclass
class MotorFaults:
    """Faults to inject into one motor's replies; counts are consumed reply by reply."""

    drop: int = 0  # the next replies not sent at all
    corrupt: int = 0  # the next replies sent with the id byte garbled
    delay: float = 0.0  # s added to every reply
    error: MotorError = MotorError.NONE  # reported in byte 7 of 8-byte replies


@dataclass
class EmulatedMotor:
    motor_id: int
    model: MotorModel
    reply_length: int = 8
    inertia: float = 0.02  # kg·m² at the output, for the built-in physics
    damping: float = 0.1  # N·m·s/rad
    angle: float = 0.0  # absolute output angle (rad); the encoder reads angle − zero
    velocity: float = 0.0
    zero: float = 0.0
    enabled: bool = False
    command: MitCommand = _IDLE
    applied_torque: float = 0.0
    last_command: float | None = None  # emulator clock of the last command frame
    watchdog_tripped: bool = False
    longest_silence: float = 0.0  # s: the longest gap between commands in motor mode
    faults: MotorFaults = field(default_factory=MotorFaults)

    @property
    def position(self) -> float:
        return self.angle - self.zero

    def control_torque(self) -> float:
        if not self.enabled:
            return 0.0
        c = self.command
        tau = c.kp * (c.position - self.position) + c.kd * (c.velocity - self.velocity) + c.torque
        return self.model.torque.clamp(tau)

    def watch(self, now: float) -> None:
        """The firmware's watchdog at ``now`` (emulator clock)."""
        if (self.enabled and self.last_command is not None and not self.watchdog_tripped
                and now - self.last_command > WATCHDOG_S):
            # Firmware behaviour: silence zeroes the gains and the arm goes limp.
            self.command = replace(self.command, kp=0.0, kd=0.0, torque=0.0)
            self.watchdog_tripped = True

    def integrate(self, start: float, dt: float, steps: int) -> None:
        """The built-in physics (inertia and damping under the MIT law) over ``steps``
        steps of ``dt`` from ``start``: the same arithmetic as a step at a time through
        `watch` and `control_torque`, in local variables, because 32 motors at 2 kHz are
        most of what the emulators cost beside the host."""
        t, c = start, self.command
        kp, kd, tff, target, target_velocity = c.kp, c.kd, c.torque, c.position, c.velocity
        low, high = self.model.torque.low, self.model.torque.high
        angle, velocity, zero, enabled = self.angle, self.velocity, self.zero, self.enabled
        damping, inertia = self.damping, self.inertia
        watching = enabled and self.last_command is not None and not self.watchdog_tripped
        last = self.last_command if self.last_command is not None else 0.0
        tau = self.applied_torque
        for _ in range(steps):
            t += dt
            if watching and t - last > WATCHDOG_S:
                self.watch(t)
                kp = kd = tff = 0.0
                watching = False
            tau = (min(max(kp * (target - (angle - zero)) + kd * (target_velocity - velocity)
                           + tff, low), high) if enabled else 0.0)
            velocity += dt * (tau - damping * velocity) / inertia
            angle += dt * velocity
        self.angle, self.velocity, self.applied_torque = angle, velocity, tau


class MotorEmulator:
    """Motors on virtual channel ``channel``; replies go to ``master_id``.

    With ``bitrate`` set, frames are serialized on a modelled bus: each received command
    and each reply occupies its frame's bit time, so a reply comes no earlier than real
    hardware would allow.
    """

    def __init__(self, channel: str, motors: Sequence[EmulatedMotor], *, master_id: int = 0,
                 interface: str = "virtual", bitrate: float | None = None,
                 worst_case_stuffing: bool = False, physics: Physics | None = None,
                 step: float = 5e-4, bus_options: Mapping[str, Any] | None = None) -> None:
        ids = [m.motor_id for m in motors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate motor ids {ids}")
        self.motors = {m.motor_id: m for m in motors}
        self.master_id = master_id
        self.bitrate = bitrate
        self.worst_case_stuffing = worst_case_stuffing
        self.physics = physics
        self.step = step
        # ``bus_options``: the interface's own arguments (unixcan's ``node="device"``).
        self._bus = can.Bus(channel=channel, interface=interface, **(bus_options or {}))
        self._link = link_for(self._bus)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._simulated_torque: dict[int, float] = {}  # by motor id, from the physics
        self._outbox: list[tuple[float, int, bytes]] = []  # (due, sequence, data) heap
        self._sequence = 0
        self.unsent = 0  # replies no host took (unixcan: none there, or its queue full)
        self.replies_sent = 0  # replies put on the bus: what a test waits on, not on time
        self._bus_free_at = 0.0
        self._now = time.monotonic()
        self._cpu_at_stop = 0.0
        self._thread = threading.Thread(target=self._run, name=f"mit-emulator-{channel}",
                                        daemon=True)

    def __enter__(self) -> MotorEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._now = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        self._cpu_at_stop = self.cpu_seconds()
        self._stop.set()
        if self._thread.ident is not None:  # never started: served by a group, or not at all
            self._thread.join(timeout=1.0)
        self._bus.shutdown()

    def cpu_seconds(self) -> float:
        """CPU time the emulator's thread has used: what emulating the motors costs the
        process (benchmarks/can_bus.py), apart from the host's own loop."""
        ident = self._thread.ident
        if ident is None or not self._thread.is_alive():
            # A finished thread's clock is gone (its id may be reused): the last reading.
            return self._cpu_at_stop
        return time.clock_gettime(time.pthread_getcpuclockid(ident))

    def snapshot(self, motor_id: int) -> EmulatedMotor:
        """A consistent copy of one motor's state, safe to read from another thread."""
        with self._lock:
            self._catch_up()
            m = self.motors[motor_id]
            return replace(m, faults=replace(m.faults))

    def inject(self, motor_id: int, **faults: object) -> None:
        """Set fault fields (``drop=2``, ``error=MotorError.ENCODER``, ...) for one motor."""
        with self._lock:
            for key, value in faults.items():
                if key not in MotorFaults.__dataclass_fields__:
                    raise TypeError(f"unknown fault {key!r}")
                setattr(self.motors[motor_id].faults, key, value)

    def commands(self) -> dict[int, tuple[MitCommand | None, float]]:
        """Per motor id: the command its control law runs now (None out of motor mode: the
        shaft is free) and its zero, read at one instant; a simulator standing behind the
        emulator (``control.hardware.coupling``) applies these itself."""
        with self._lock:
            return {i: (m.command if m.enabled else None, m.zero)
                    for i, m in self.motors.items()}

    def teleport(self, angles: Mapping[int, float]) -> None:
        """Shafts put at absolute angles, at rest, each motor's command retargeted there: a
        simulator's reset must not leave the gains pulling the joints back to where they
        were (which no real arm can be asked to do in one step)."""
        with self._lock:
            self._catch_up()
            for i, angle in angles.items():
                m = self.motors[i]
                m.angle, m.velocity = angle, 0.0
                m.command = replace(m.command, position=m.position, velocity=0.0)

    def move(self, motor_id: int, angle: float, velocity: float = 0.0) -> None:
        """Put a motor's output somewhere by hand (an operator moving a limp arm)."""
        with self._lock:
            self._catch_up()
            self.motors[motor_id].angle = angle
            self.motors[motor_id].velocity = velocity

    def send_error_frame(self) -> None:
        """What a controller reports when the bus goes off (socketcan CAN_ERR_BUSOFF)."""
        self._bus.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8,
                                   data=bytes(8), is_extended_id=False))

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._link.recv(self._wait())
            # A cycle's frames come in a burst: take every one already queued at once, so the
            # physics and the lock are paid once per burst, not per frame.
            burst = []
            while msg is not None:
                burst.append(msg)
                msg = self._link.recv(0.0)
            self._serve(burst)

    def _wait(self) -> float:
        """How long the emulator may wait for a frame: until its next reply falls due."""
        # A simulator standing behind the emulator runs in real time, a step per step.
        timeout = self.step if self.physics is not None else IDLE_WAKE_S
        if self._outbox:
            timeout = max(0.0, min(timeout, self._outbox[0][0] - time.monotonic()))
        return timeout

    def _serve(self, burst: Sequence[can.Message]) -> None:
        """The frames of a burst taken in, and the replies due by now sent."""
        now = time.monotonic()
        # A frame is on the wire from the moment it was sent, not from when this thread
        # got round to it: the bus timing starts at the frame's own (wall-clock) stamp.
        wall_to_monotonic = now - time.time()
        with self._lock:
            self._advance(now)
            for m in burst:
                if not m.is_error_frame:
                    sent = m.timestamp + wall_to_monotonic if m.timestamp else now
                    self._receive(m, now, min(now, sent))
            due = self._due(now)
        for data in due:
            try:
                self._link.send(self.master_id, data)
                self.replies_sent += 1
            except can.CanOperationError:
                # No host to take it (gone, or its queue full): a real motor's frame that no
                # node acknowledges is lost the same way, and the motor carries on.
                self.unsent += 1

    def _catch_up(self) -> None:
        """The built-in physics brought up to now (under the lock), before the state is read
        or set from outside; a simulator's physics is only ever stepped by the emulator's
        own thread."""
        if self.physics is None:
            self._advance(time.monotonic())

    def _advance(self, now: float) -> None:
        # Whole steps only: a wake-up for each reply of a burst (every ~0.25 ms with the
        # timing model) must not pay a physics step of its own.
        if self.physics is None:
            end, steps = self._now, 0
            while now - end >= self.step:
                end += self.step
                steps += 1
            for m in self.motors.values():
                m.integrate(self._now, self.step, steps)
            self._now = end
            return
        while now - self._now >= self.step:
            dt = self.step
            self._now += dt
            for m in self.motors.values():
                m.watch(self._now)
                m.applied_torque = m.control_torque()
            states = self.physics({i: m.applied_torque for i, m in self.motors.items()}, dt)
            for i, state in states.items():
                m = self.motors[i]
                m.angle, m.velocity = state[0], state[1]
                if len(state) > 2:
                    m.applied_torque = self._simulated_torque[i] = state[2]

    def _receive(self, msg: can.Message, now: float, sent: float) -> None:
        m = self.motors.get(msg.arbitration_id)
        if m is None or msg.is_remote_frame:
            return
        data = bytes(msg.data)
        kind = special_kind(data)
        if kind is Special.ENTER_MOTOR_MODE:
            m.enabled = True
            m.command, m.last_command, m.watchdog_tripped = _IDLE, now, False
        elif kind is Special.EXIT_MOTOR_MODE:
            m.enabled, m.command = False, _IDLE
        elif kind is Special.SET_ZERO:
            m.zero = m.angle
        else:
            try:
                command = unpack_command(data, m.model)
            except MitError:
                return  # the firmware ignores frames it cannot parse, and does not answer
            if m.enabled and m.last_command is not None:
                m.longest_silence = max(m.longest_silence, now - m.last_command)
            m.last_command, m.watchdog_tripped = now, False
            if m.enabled:
                m.command = command
        # The firmware's current loop runs at tens of kHz: by the time it answers, the new
        # command already sets the torque it reports (unless a simulator applies the law).
        if m.motor_id not in self._simulated_torque:
            m.applied_torque = m.control_torque()
        self._reply(m, len(data), now, sent)

    def _reply(self, m: EmulatedMotor, request_dlc: int, now: float, sent: float) -> None:
        due = now
        if self.bitrate is not None:
            stuffing = self.worst_case_stuffing
            start = max(sent, self._bus_free_at)
            due = start + (frame_bits(request_dlc, stuffing)
                           + frame_bits(m.reply_length, stuffing)) / self.bitrate
            self._bus_free_at = due
        if m.faults.drop > 0:
            m.faults.drop -= 1
            return
        data = bytearray(pack_reply(
            MotorReply(m.motor_id, m.position, m.velocity, m.applied_torque, extra=40,
                       error=m.faults.error), m.model, m.reply_length))
        if m.faults.corrupt > 0:
            m.faults.corrupt -= 1
            data[0] ^= 0x80
        self._sequence += 1
        heapq.heappush(self._outbox, (due + m.faults.delay, self._sequence, bytes(data)))

    def _due(self, now: float) -> list[bytes]:
        out = []
        while self._outbox and self._outbox[0][0] <= now:
            out.append(heapq.heappop(self._outbox)[2])
        return out


class EmulatorGroup:
    """Several emulators served by one thread, on an interface whose buses are sockets
    (unixcan, socketcan): one ``select`` over all of them, and one wake-up for the replies
    that fall due together on buses working in parallel. Four emulators, a thread each,
    spend a third more CPU handing the interpreter to one another (benchmarks/can_bus.py,
    where the group is a process of its own standing in for the robot's motors)."""

    def __init__(self, emulators: Sequence[MotorEmulator]) -> None:
        self.emulators = list(emulators)
        try:
            self._sockets = [e._bus.fileno() for e in self.emulators]
        except NotImplementedError as e:
            raise ValueError("an emulator group needs buses with a file descriptor "
                             "(unixcan, socketcan); run emulators on virtual alone") from e
        self._stop = threading.Event()
        self._cpu_at_stop = 0.0
        self._thread = threading.Thread(target=self._run, name="mit-emulator-group",
                                        daemon=True)

    def __enter__(self) -> EmulatorGroup:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        for e in self.emulators:
            e._now = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        self._cpu_at_stop = self.cpu_seconds()
        self._stop.set()
        self._thread.join(timeout=1.0)
        for e in self.emulators:
            e.stop()  # never started on its own thread: only its bus to close

    def cpu_seconds(self) -> float:
        """CPU time the group's thread has used."""
        ident = self._thread.ident
        if ident is None or not self._thread.is_alive():
            return self._cpu_at_stop
        return time.clock_gettime(time.pthread_getcpuclockid(ident))

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = min(e._wait() for e in self.emulators)
            ready = set(select.select(self._sockets, [], [], timeout)[0])
            for e, fd in zip(self.emulators, self._sockets, strict=True):
                burst = []
                if fd in ready:
                    while (msg := e._link.recv(0.0)) is not None:
                        burst.append(msg)
                e._serve(burst)
