"""What the control session drives: the plant (the simulated robot, or the robot on its buses).

The session runs the same episodes on either: it asks the plant for its devices, its clock,
a reset, what is known of the world (task progress, object state) and camera frames, and
calls `advance` after every joint cycle. `SimPlant` steps MuJoCo once per cycle, so headless
runs go as fast as the CPU allows; the CAN plant (`control.hardware.plant`) runs on the wall
clock and needs commands between episodes too, or the motors' watchdog lets the arms go.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Protocol

import numpy as np

from control.core.devices import BaseDevice, JointDevice
from control.core.timing import physics_steps
from control.sim.backend import SimBackend
from control.tasks.base import Split
from control.tasks.env import TaskEnv


class Plant(Protocol):
    env: TaskEnv  # the task and the robot's descriptions, layout and limits
    realtime: bool  # the devices live on the wall clock: the loop must keep pace
    continuous: bool  # the motors need commands between episodes too (hold them)

    @property
    def follower(self) -> JointDevice: ...

    @property
    def leader(self) -> JointDevice: ...

    @property
    def base(self) -> BaseDevice: ...

    @property
    def sim(self) -> SimBackend | None:
        """The simulated world behind the devices, where there is one: the simulated
        operator and the 3D view's gizmos push its leader's handles."""

    def start(self) -> None:
        """Power the devices (motor mode, base command mode); idempotent. Called right
        before the first joint cycle, never earlier: the motors' watchdog starts with it."""

    def reset(self, seed: int, split: Split) -> dict[str, object]:
        """Set up the next episode; returns what is known of its placement."""

    def before_start(self) -> None:
        """Right before an episode's START, once its parts are made: where nobody's hand
        is on a simulated leader, it is put back where the follower is (see CanPlant)."""

    def now(self) -> float:
        """The episode's time (s), in which the devices' readings advance."""

    def advance(self) -> None:
        """After each joint cycle: let time pass (one physics step in simulation)."""

    def progress(self) -> tuple[bool, ...]:
        """The task's subtasks done so far (all False where nothing can tell)."""

    def objects(self) -> dict[str, np.ndarray]:
        """Object state for the observation (empty where nothing measures it)."""

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """(height, width) of each camera recorded per step."""

    def frames(self) -> dict[str, np.ndarray]:
        """The cameras' latest frames, one per name of ``camera_sizes``."""

    def preview(self, size: tuple[int, int]) -> dict[str, np.ndarray]:
        """The cameras as they are now, for a live view: the recorded frames, or, when
        none are recorded, frames of about ``size`` (height, width) where they can be had."""

    def world(self) -> contextlib.AbstractContextManager[object]:
        """Hold while touching the simulated world from the control thread."""

    def close(self) -> None: ...


class SimPlant:
    """The MuJoCo robot and leader, as many physics steps per joint cycle as make the
    joint period of the env's timing: simulated time keeps the loop's clock at any rate."""

    continuous = False

    def __init__(self, env: TaskEnv, *, realtime: bool = False,
                 image_size: tuple[int, int] | None = None) -> None:
        if env.sim.leader is None:
            raise ValueError("the control session needs the simulated leader (with_leader)")
        self.substeps = physics_steps(env.config.timing.joint_period, env.sim.timestep)
        self.env = env
        self.sim: SimBackend | None = env.sim
        self.follower, self.leader, self.base = env.sim.follower, env.sim.leader, env.sim.base
        self.realtime = realtime
        self.image_size = image_size
        # The frames of the last simulated instant rendered: the recorder, the 3D view and
        # the console's live cameras all ask at the same policy step, for one render.
        self._rendered: tuple[tuple[float, bytes], dict[str, np.ndarray]] | None = None

    def start(self) -> None:
        pass

    def reset(self, seed: int, split: Split) -> dict[str, object]:
        self.env.reset(seed, split)
        sync_leader(self.env)
        return dict(self.env.episode)

    def before_start(self) -> None:
        pass  # the reset synced the leader, and nothing ran since

    def now(self) -> float:
        return self.env.sim.time

    def advance(self) -> None:
        self.env.sim.step(self.substeps)

    def progress(self) -> tuple[bool, ...]:
        return self.env.update_progress()

    def objects(self) -> dict[str, np.ndarray]:
        return self.env.task.objects(self.env.sim)

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        size = self.image_size
        return {c.name: size for c in self.env.robot.cameras} if size is not None else {}

    def frames(self) -> dict[str, np.ndarray]:
        # Time and state: a reset starts every episode at time 0, with the scene moved.
        now = (self.env.sim.time, self.env.sim.data.qpos.tobytes())
        if self._rendered is None or self._rendered[0] != now:
            self._rendered = (now, {name: self.env.sim.render(name, h, w)
                                    for name, (h, w) in self.camera_sizes().items()})
        return self._rendered[1]

    def preview(self, size: tuple[int, int]) -> dict[str, np.ndarray]:
        if self.camera_sizes():
            return self.frames()
        return {c.name: self.env.sim.render(c.name, *size) for c in self.env.robot.cameras}

    @contextlib.contextmanager
    def world(self) -> Iterator[object]:
        yield self.env.sim  # one thread steps and reads: nothing to guard

    def close(self) -> None:
        self.env.sim.close()


def sync_leader(env: TaskEnv) -> None:
    """The leader starts where the follower is (on hardware the safe-start ramp does it)."""
    sim = env.sim
    assert sim.leader is not None
    follower = sim.follower.read()
    arm = [env.layout.index(n) for n in sim.leader.joint_names]
    sim.set_leader_positions(dict(zip(sim.leader.joint_names, follower.position[arm],
                                      strict=True)))
    sim.forward()
