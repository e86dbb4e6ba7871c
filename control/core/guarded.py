"""The three devices as the control core sees them: read once a cycle with every check that
can stop the robot, and damped when it is stopped.

A reading is refused (the core goes to SAFE) for a bus error, a stale or non-finite reading
(the watchdogs), a fault the device reports of itself (a motor's error code, the base's
e-stop) or a joint past its limits. Damping goes to every device that still listens, with
gravity compensation for those whose readings are fresh, so an arm holds instead of sinking.
"""

from __future__ import annotations

import contextlib

import numpy as np

from control.core.devices import BaseDevice, BaseState, JointDevice, JointState, MotorCommand
from control.core.safety import Fault, JointLimits, SafetyConfig, Watchdog, check_limits
from control.robot.dynamics import RobotModel

Readings = tuple[JointState, JointState, BaseState]


class GuardedDevices:
    def __init__(self, follower: JointDevice, leader: JointDevice, base: BaseDevice,
                 limits: tuple[JointLimits, JointLimits], models: tuple[RobotModel, RobotModel],
                 safe_kd: tuple[np.ndarray, np.ndarray], period: float,
                 safety: SafetyConfig) -> None:
        self.follower, self.leader, self.base = follower, leader, base
        self._limits, self._models, self._safe_kd = limits, models, safe_kd
        self._safety = safety
        self._watchdogs = {name: Watchdog(name, period, safety)
                           for name in ("follower", "leader")}
        self._watchdogs["base"] = Watchdog("base", period, safety, safety.base_watchdog)
        self._fresh: dict[str, bool] = {}

    def read(self) -> Readings | Fault:
        """All three readings, or the bus error that stopped them."""
        try:
            return self.follower.read(), self.leader.read(), self.base.read()
        except Exception as exc:  # a bus error is a fault, not a crash of the loop
            return Fault("device", "bus", f"{type(exc).__name__}: {exc}")

    def check(self, now: float, readings: Readings) -> list[Fault]:
        """What is wrong with these readings and with the devices that gave them."""
        f, lead, b = readings
        faults = []
        for name, stamp, position in (("follower", f.stamp, f.position),
                                      ("leader", lead.stamp, lead.position),
                                      ("base", b.stamp, b.pose)):
            fault = self._watchdogs[name].check(stamp, now)
            self._fresh[name] = fault is None and bool(np.all(np.isfinite(position)))
            if fault is not None:
                faults.append(fault)
        # What the devices report of themselves: a motor's error code (over-temperature, an
        # encoder), the base's e-stop or error bits. Simulated devices report none.
        for device in (self.follower, self.leader, self.base):
            faults += device.faults()
        follower_limits, leader_limits = self._limits
        return (faults + check_limits("follower", f, follower_limits, self._safety)
                + check_limits("leader", lead, leader_limits, self._safety))

    def clear_faults(self) -> None:
        """A device that latched its fault (the base after a feedback timeout) is given
        another chance: if the cause is still there, its next reading faults again."""
        for device in (self.follower, self.leader, self.base):
            device.clear_fault()

    def write_safe(self, f: JointState | None = None, lead: JointState | None = None) -> None:
        """Damping on every motor that still listens; a device whose readings are fresh also
        gets its gravity compensation."""
        for name, device, kd, state, model in (
                ("follower", self.follower, self._safe_kd[0], f, self._models[0]),
                ("leader", self.leader, self._safe_kd[1], lead, self._models[1])):
            command = MotorCommand.damping(len(kd), kd)
            if state is not None and self._fresh.get(name, False):
                command = MotorCommand(command.position, command.velocity, command.kp,
                                       command.kd, model.gravity(state.position))
            # The bus may be the fault: damping goes to whoever still hears it.
            with contextlib.suppress(Exception):
                device.write(command)
        with contextlib.suppress(Exception):
            self.base.write(0.0, 0.0, 0.0)
