"""The robot on its CAN buses as the control session's plant (`control.session.plant.Plant`).

Real buses (socketcan) drive the real robot: nothing measures the task, so an episode ends
with the operator's save or discard and its label. With every interface of the config set to
``virtual``, emulated motors and an emulated base stand behind the buses with the simulation
behind them (`control.hardware.coupling`): the whole hardware path, frames and timing
included, drives simulated physics, and the task's progress and objects are known again.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from control.core.devices import MotorCommand
from control.core.safety import SafetyConfig
from control.hardware.backend import BusWrapper, build_devices
from control.hardware.cameras import CameraSet, open_cameras
from control.hardware.canlog import CandumpWriter, LoggedBus
from control.hardware.config import ConfigError, RobotConfig
from control.hardware.coupling import SimCoupling
from control.session.plant import sync_leader
from control.sim.backend import SimBackend
from control.tasks.base import Split
from control.tasks.env import TaskEnv

# On exit the arms sink under damping alone (SAFE's law without gravity compensation) for
# this long before the motors leave motor mode and go limp: they come down slowly instead of
# dropping from wherever they were.
SHUTDOWN_DAMPING_S = 1.0
RESET_EXCHANGES = 20  # tries for one exchange in which every motor answers in time
TORSO_SINK_KD = 3000.0  # N·s/m: the gantry comes down at a few cm/s under its own weight


def is_emulated(config: RobotConfig) -> bool:
    interfaces = {b.interface for b in config.buses}
    if config.base is not None:
        interfaces.add(config.base.interface)
    if "virtual" in interfaces and len(interfaces) > 1:
        raise ConfigError("bus interfaces: either all virtual (emulated robot) or none, got "
                          + ", ".join(sorted(interfaces)))
    return interfaces == {"virtual"}


class CanPlant:
    """Follower, leader and base on the config's buses; on the wall clock, always commanded."""

    realtime = True
    continuous = True

    def __init__(self, env: TaskEnv, config: RobotConfig, *, log_can: Path | None = None,
                 log_channels: dict[str, str] | None = None, reply_timeout: float = 0.003,
                 enable_timeout: float = 0.05, timing: bool = False) -> None:
        """``log_channels``: the channel each bus (by name, and "base") is logged under,
        where it differs from the config's (an emulated copy of a real robot's config)."""
        self.env = env
        self.config = config
        self.coupling: SimCoupling | None = None
        self.cameras: CameraSet | None = None  # the config's cameras, on the real robot
        self._log: IO[str] | None = None
        wrap: BusWrapper | None = None
        if log_can is not None:
            self._log = open(log_can, "w", encoding="utf-8")  # noqa: SIM115 (closed in close)
            writer = CandumpWriter(self._log)
            # Logged under each bus's channel, so that `can decode --config` maps the frames.
            channels = {b.name: b.channel for b in config.buses}
            if config.base is not None:
                channels["base"] = config.base.channel
            channels.update(log_channels or {})
            wrap = lambda bus, name: LoggedBus(bus, writer, channels[name])  # noqa: E731
        try:
            if is_emulated(config):
                self.coupling = SimCoupling(env.sim, config, timing=timing)
                # Start where an episode would, so the motors' first readings are in range.
                self.coupling.world(lambda: self._place(0, "train"))
            else:
                self.cameras = open_cameras(config.cameras)
            self.follower, self.leader, self.base = build_devices(
                config, reply_timeout=reply_timeout, enable_timeout=enable_timeout, wrap=wrap)
        except BaseException:
            self._close_log()
            if self.cameras is not None:
                self.cameras.close()
            if self.coupling is not None:
                self.coupling.stop()
            raise
        self.sim: SimBackend | None = env.sim if self.coupling is not None else None
        self._started = False
        self._t0 = time.monotonic()

    # -- the session's side --------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            return
        if self.coupling is not None:
            self.coupling.start()
        if self.cameras is not None:
            self.cameras.start()
        try:
            self.follower.enable()
            self.leader.enable()
            self.base.start()
        except BaseException:
            # Motors already in motor mode, with no command, are limp arms that look alive:
            # close() damps them and lets them go, as on exit.
            self._started = True
            raise
        self._started = True

    def reset(self, seed: int, split: Split) -> dict[str, object]:
        self._t0 = time.monotonic()
        if self.coupling is None:
            # The lab sets the scene; the seed only names the episode.
            return {"seed": seed, "split": split, "backend": "can"}
        info = self.coupling.world(lambda: self._place(seed, split))
        assert isinstance(info, dict)
        if self._started:
            self._exchange_at_new_pose()
        return {**info, "backend": "can-emulated"}

    def before_start(self) -> None:
        """On the emulated robot, the simulated leader back where the follower is: the reset
        put it there, but the hold while the episode's parts were made (a recorder opening,
        seconds) let it float, and on a loaded host, whose cycles can come later than the
        motors' 25 ms watchdog, it sinks (0.3-1.1 rad seen beside the test suite) until the
        safe start refuses it. A person at a real robot brings the leader over themselves."""
        if self.coupling is None or not self._started:
            return
        self.coupling.world(lambda: sync_leader(self.env))
        self._exchange_at_new_pose()

    def _exchange_at_new_pose(self) -> None:
        """The readings in hand answer commands sent before the reset's teleport: one
        exchange brings the new pose, so the episode's first hold is where the arms now
        are. It repeats the last command (its gains and feed-forward) at the new pose, as
        the emulators already do, so no joint feels a step."""
        with self.world():
            poses = [self.env.sim.follower.read().position]
            assert self.env.sim.leader is not None
            poses.append(self.env.sim.leader.read().position)
        # Until every motor has answered one exchange in time: on a loaded host a reply can
        # miss its deadline, and a stale leader against a fresh follower refuses the start.
        for _ in range(RESET_EXCHANGES):
            missing = self.follower.stats.missing + self.leader.stats.missing
            for group, q in zip((self.follower, self.leader), poses, strict=True):
                last = group.last_command
                if last is None:
                    continue
                with contextlib.suppress(Exception):
                    group.write(MotorCommand(q, np.zeros(len(q)), last.kp, last.kd,
                                             last.torque))
            for group in (self.follower, self.leader):
                with contextlib.suppress(Exception):
                    group.exchange()
            if self.follower.stats.missing + self.leader.stats.missing == missing:
                return

    def _place(self, seed: int, split: Split) -> dict[str, object]:
        self.env.reset(seed, split)
        sync_leader(self.env)
        return dict(self.env.episode)

    def now(self) -> float:
        """Wall time since the reset on the robot; on the emulated robot the simulation's
        own time, so that the episode's length, the policy's rate and the recording follow
        what the world did even when the physics thread falls behind the wall clock."""
        if self.coupling is not None:
            return self.env.sim.time
        return time.monotonic() - self._t0

    def advance(self) -> None:
        pass  # time passes by itself; the loop keeps the pace

    def progress(self) -> tuple[bool, ...]:
        if self.coupling is None:
            return tuple(False for _ in self.env.task.subtask_names)
        with self.coupling.lock:
            return self.env.update_progress()

    def objects(self) -> dict[str, np.ndarray]:
        if self.coupling is None:
            return {}
        with self.coupling.lock:
            return self.env.task.objects(self.env.sim)

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        if self.cameras is not None:
            return self.cameras.sizes()
        size = self.env.config.image_size
        if size is not None:
            return {c.name: size for c in self.env.robot.cameras}  # rendered, as in sim
        return {}

    def frames(self) -> dict[str, np.ndarray]:
        """Each camera's newest frame captured by now (the step being recorded)."""
        if self.cameras is not None:
            return self.cameras.frames_at(time.monotonic())
        sizes = self.camera_sizes()
        if self.coupling is None or not sizes:
            return {}
        with self.coupling.lock:
            return {name: self.env.sim.render(name, h, w) for name, (h, w) in sizes.items()}

    def preview(self, size: tuple[int, int]) -> dict[str, np.ndarray]:
        # The real cameras' newest frames, captured on their own threads. Nothing is
        # rendered here for an emulated robot: a render takes tens of milliseconds on a
        # CPU, in the joint loop, past the motors' 25 ms watchdog.
        return self.frames() if self.cameras is not None else {}

    @contextlib.contextmanager
    def world(self) -> Iterator[object]:
        if self.coupling is None:
            yield None
            return
        with self.coupling.lock:
            yield self.env.sim

    def close(self) -> None:
        try:
            if self._started:
                self._damp(SHUTDOWN_DAMPING_S)
                try:
                    self.follower.disable()
                finally:
                    self.leader.disable()  # whatever became of the follower's buses
        finally:
            for device in (self.follower, self.leader, self.base):
                with contextlib.suppress(Exception):
                    device.close()
            if self.coupling is not None:
                self.coupling.stop()
            if self.cameras is not None:
                self.cameras.close()
            self._close_log()

    def _damp(self, seconds: float) -> None:
        """Damping only, as in SAFE: an arm let go of mid-air sinks instead of dropping."""
        s = SafetyConfig()
        kd_f = np.array([s.safe_kd_gripper if n.endswith("_gripper") else
                         TORSO_SINK_KD if n == "torso_lift" else s.safe_kd_arm
                         for n in self.follower.joint_names])
        kd_l = np.full(len(self.leader.joint_names), s.safe_kd_arm)
        end = time.monotonic() + seconds
        self.base.stop()
        while time.monotonic() < end:
            # Each group on its own: a follower bus that fails must not leave the leader
            # undamped for the whole second.
            for group, kd in ((self.follower, kd_f), (self.leader, kd_l)):
                with contextlib.suppress(Exception):
                    group.write(MotorCommand.damping(len(kd), kd))
                    group.exchange()
            time.sleep(0.002)

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
