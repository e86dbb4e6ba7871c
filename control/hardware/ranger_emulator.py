"""An emulated Ranger Mini 2 on the far side of a python-can bus.

Like the real base it ignores motion commands until CAN command mode is enabled (0x421),
follows 0x141 / 0x111 instantly (no wheel-steering transient), stops by itself when 0x111
has not come for ``command_timeout``, integrates its pose from what it is doing and sends
0x211 / 0x221 / 0x291 / 0x311 at ``feedback_rate``. ``silence()`` stops the feedback for
the host's timeout tests while the base keeps obeying.
"""

from __future__ import annotations

import math
import threading
import time

import can
import numpy as np

from control.hardware.ranger import (
    ENABLE_ID,
    MAX_SPEED,
    MODE_ID,
    MODE_STATE_ID,
    MOTION_ID,
    MOTION_STATE_ID,
    ODOMETRY_ID,
    STATE_ID,
    TRACK,
    Motion,
    MotionMode,
    RangerStatus,
    body_velocity,
    pack_motion,
    pack_odometry,
    pack_status,
    unpack_motion,
)


class RangerEmulator:
    def __init__(self, channel: str, interface: str = "virtual", *,
                 feedback_rate: float = 50.0, command_timeout: float = 0.1,
                 battery_voltage: float = 26.4) -> None:
        self.period = 1.0 / feedback_rate
        self.command_timeout = command_timeout
        self.can_mode = False
        self.mode = MotionMode.DUAL_ACKERMANN
        self.motion = Motion()
        self.pose = np.zeros(3)  # x, y, yaw in the start frame
        self.odometer = np.zeros(2)  # left, right wheel travel (m)
        self.status = RangerStatus(battery_voltage=battery_voltage)
        self.commands = 0
        self._last_command = -math.inf
        self._silent = threading.Event()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._bus = can.Bus(channel=channel, interface=interface)
        self._thread = threading.Thread(target=self._run, name=f"ranger-emu-{channel}",
                                        daemon=True)

    def __enter__(self) -> RangerEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._bus.shutdown()

    def silence(self, silent: bool = True) -> None:
        """Stop (or resume) sending feedback, as a base whose CAN transceiver died would."""
        if silent:
            self._silent.set()
        else:
            self._silent.clear()

    def set_status(self, status: RangerStatus) -> None:
        with self._lock:
            self.status = status

    def snapshot(self) -> tuple[np.ndarray, MotionMode, Motion]:
        with self._lock:
            return self.pose.copy(), self.mode, self.motion

    def _run(self) -> None:
        now = time.monotonic()
        next_feedback = now
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=max(0.0, next_feedback - time.monotonic()))
            t = time.monotonic()
            with self._lock:
                self._advance(t - now)
                now = t
                if msg is not None:
                    self._receive(msg, t)
            if t >= next_feedback:
                next_feedback = max(next_feedback + self.period, t)
                if not self._silent.is_set():
                    self._send_feedback()

    def _receive(self, msg: can.Message, now: float) -> None:
        data = bytes(msg.data)
        if msg.arbitration_id == ENABLE_ID and data:
            self.can_mode = data[0] == 0x01
        elif not self.can_mode or len(data) < 8:
            return
        elif msg.arbitration_id == MODE_ID and data[0] in MotionMode._value2member_map_:
            self.mode = MotionMode(data[0])
        elif msg.arbitration_id == MOTION_ID:
            motion = unpack_motion(data)
            self.motion = Motion(max(-MAX_SPEED, min(MAX_SPEED, motion.linear)),
                                 motion.angular, motion.lateral, motion.steering)
            self._last_command = now
            self.commands += 1

    def _advance(self, dt: float) -> None:
        if time.monotonic() - self._last_command > self.command_timeout:
            self.motion = Motion()  # the base's own command watchdog
        vx, vy, wz = body_velocity(self.mode, self.motion)
        yaw = self.pose[2] + 0.5 * dt * wz
        c, s = math.cos(yaw), math.sin(yaw)
        self.pose += dt * np.array([c * vx - s * vy, s * vx + c * vy, wz])
        self.odometer += dt * np.array([vx - wz * TRACK / 2, vx + wz * TRACK / 2])

    def _send_feedback(self) -> None:
        with self._lock:
            frames = [
                (STATE_ID, pack_status(RangerStatus(
                    self.status.vehicle_state, 1 if self.can_mode else 0,
                    self.status.battery_voltage, self.status.error_code))),
                (MODE_STATE_ID, bytes([self.mode]) + bytes(7)),
                (MOTION_STATE_ID, pack_motion(self.motion)),
                (ODOMETRY_ID, pack_odometry(*(round(1e3 * d) for d in self.odometer))),
            ]
        for arbitration_id, data in frames:
            self._bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                       is_extended_id=False))
