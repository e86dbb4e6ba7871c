"""The simulated robot behind the CAN emulators: the whole hardware path drives MuJoCo.

Every emulated motor's shaft is one joint of the simulation (follower or leader): the
emulators answer the host's frames as the firmware would (motor mode, watchdog, set zero,
timing), while a physics thread steps MuJoCo on the wall clock with the control law each
motor runs at that instant, mapped from the motor's frame to the joint's (direction, zero
offset, gear ratio), and publishes the joints back as shaft angles, velocities and the
torque the simulation applied, which the motors report. The base's emulator drives the
simulated base with the motion it was last commanded.

MuJoCo integrates the MIT law implicitly (as `SimJointDevice` does), so gains stiff enough
to be unstable as explicit torques stay stable. The motor model's torque limit is not
applied to the simulated joint (its actuator's force range is); a reply encodes the torque
within the model's range, as the firmware's would.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from control.core.devices import MotorCommand
from control.hardware.backend import Emulators, start_emulators
from control.hardware.config import BusConfig, RobotConfig
from control.hardware.emulator import Physics
from control.hardware.ranger import body_velocity
from control.sim.backend import SimBackend, SimJointDevice

BEHIND_S = 0.05  # physics this far behind the wall clock re-anchors (slow motion, no burst)


@dataclass(frozen=True)
class _BusMap:
    """One bus's motors as joints of one simulated device, as arrays in bus order."""

    ids: tuple[int, ...]
    device: str  # "follower" | "leader"
    index: np.ndarray  # the joints' places in the device
    direction: np.ndarray
    offset: np.ndarray  # the config's zero offset (motor rad at joint zero)
    ratio: np.ndarray  # joint unit per motor rad


@dataclass
class CouplingStats:
    timestep: float  # s of simulated time per physics step
    steps: int = 0  # physics steps taken
    reanchors: int = 0  # times the physics fell behind the wall clock and skipped ahead
    seconds: float = 0.0  # wall time the physics thread ran

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second over the run (1.0: kept the wall clock)."""
        return 0.0 if self.seconds <= 0 else self.steps * self.timestep / self.seconds


class SimCoupling:
    """Emulators for a virtual ``config`` whose motors are the joints of ``sim``.

    ``lock`` guards the simulation: hold it to read or change the world (reset, task
    progress, object state, rendering) from another thread."""

    def __init__(self, sim: SimBackend, config: RobotConfig, *, timing: bool = False) -> None:
        if sim.leader is None:
            raise ValueError("the coupling needs a simulated leader for the leader buses")
        self.sim = sim
        self.lock = threading.RLock()
        self.stats = CouplingStats(sim.timestep)
        devices = {"follower": sim.follower, "leader": sim.leader}
        self._devices: dict[str, SimJointDevice] = devices
        self._maps = {b.name: self._map(b, devices[b.role]) for b in config.buses}
        self._state_lock = threading.Lock()
        self._shafts: dict[str, dict[int, tuple[float, float, float]]] = {}
        self._publish()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.emulators: Emulators = start_emulators(config, timing=timing,
                                                    physics=self._physics_for)

    @staticmethod
    def _map(bus: BusConfig, device: SimJointDevice) -> _BusMap:
        names = device.joint_names
        missing = [m.joint for m in bus.motors if m.joint not in names]
        if missing:
            raise ValueError(f"bus {bus.name}: the simulation has no joint {missing[0]}")
        return _BusMap(tuple(m.id for m in bus.motors), bus.role,
                       np.array([names.index(m.joint) for m in bus.motors]),
                       np.array([m.direction for m in bus.motors], float),
                       np.array([m.zero_offset for m in bus.motors], float),
                       np.array([m.ratio for m in bus.motors], float))

    # -- the emulators' side -------------------------------------------------------------
    def _physics_for(self, bus: BusConfig) -> Physics:
        name = bus.name

        def physics(_torques: Mapping[int, float], _dt: float
                    ) -> Mapping[int, tuple[float, float, float]]:
            # The simulator moves the shafts; the emulator only reads where they are and
            # reports the torque the simulation applied.
            with self._state_lock:
                return self._shafts[name]

        return physics

    def _publish(self) -> None:
        """The joints' state as each motor's absolute shaft angle, velocity and torque."""
        shafts = {}
        for name, m in self._maps.items():
            state = self._devices[m.device].read()
            q, v, f = (state.position[m.index], state.velocity[m.index],
                       state.torque[m.index])
            angle = m.direction * q / m.ratio + m.offset
            velocity = m.direction * v / m.ratio
            torque = m.direction * f * m.ratio  # the joint force is d·τ/r
            shafts[name] = dict(zip(m.ids, zip(angle.tolist(), velocity.tolist(),
                                               torque.tolist(), strict=True), strict=True))
        with self._state_lock:
            self._shafts = shafts

    # -- the physics thread --------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-coupling",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.emulators.stop()

    def world(self, change: Callable[[], object]) -> object:
        """Change the world (a reset, a teleport) between physics steps; the motors report
        the new state from their next reply on."""
        with self.lock:
            result = change()
            self._publish()
            with self._state_lock:
                shafts = self._shafts
            for bus, emulator in self.emulators.motors.items():
                emulator.teleport({i: s[0] for i, s in shafts[bus].items()})
        return result

    def step(self) -> None:
        """One physics step with the control law every motor runs now."""
        commands = self._joint_commands()
        base = self._base_velocity()
        with self.lock:
            for name, command in commands.items():
                self._devices[name].write(command)
            if base is not None:
                self.sim.base.write(*base)
            self.sim.step(1)
            self._publish()
        self.stats.steps += 1

    def _run(self) -> None:
        dt = self.sim.timestep
        start = anchor = time.perf_counter()
        steps = 0
        while not self._stop.is_set():
            self.step()
            steps += 1
            ahead = anchor + steps * dt - time.perf_counter()
            if ahead < -BEHIND_S:
                anchor, steps = time.perf_counter(), 0
                self.stats.reanchors += 1
            # Even when catching up, give way after every step: the emulators and the host
            # share this interpreter, and a thread that never sleeps holds the GIL for its
            # whole switch interval (5 ms), longer than a motor may take to answer.
            time.sleep(max(0.0, ahead))
            self.stats.seconds = time.perf_counter() - start

    def _joint_commands(self) -> dict[str, MotorCommand]:
        fields = {name: [np.zeros(len(d.joint_names)) for _ in range(5)]
                  for name, d in self._devices.items()}
        for bus, emulator in self.emulators.motors.items():
            m = self._maps[bus]
            now = emulator.commands()
            p, v, kp, kd, t = fields[m.device]
            for k, motor_id in enumerate(m.ids):
                command, zero = now[motor_id]
                if command is None:
                    continue  # out of motor mode: nothing holds the joint
                j, d, r = m.index[k], m.direction[k], m.ratio[k]
                # Motor law in the motor's frame (encoder = shaft − zero), as joint law:
                # the joint force is d·τ/r, so the gains scale by 1/r² and targets by d·r.
                p[j] = d * r * (command.position + zero - m.offset[k])
                v[j] = d * r * command.velocity
                kp[j] = command.kp / (r * r)
                kd[j] = command.kd / (r * r)
                t[j] = d * command.torque / r
        return {name: MotorCommand(*f) for name, f in fields.items()}

    def _base_velocity(self) -> tuple[float, float, float] | None:
        base = self.emulators.base
        if base is None:
            return None
        _pose, mode, motion = base.snapshot()
        return body_velocity(mode, motion)
