"""Simulation backend: the follower in its world and the leader on its stand, stepped together.

The devices it hands out implement `control.core.devices.JointDevice` / `BaseDevice`, the same
interface as the CAN hardware, so the control loop cannot tell them apart. Simulated time is
MuJoCo's; `RealtimePacer` ties it to the wall clock only when a person is in the loop.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Sequence

import mujoco
import numpy as np

from control.core.devices import BaseState, JointState, MotorCommand, base_command
from control.core.safety import Fault
from control.robot.description import RobotDescription
from control.sim.world import HAND_PREFIX


class RendererUnavailableError(RuntimeError):
    """Offscreen rendering cannot start (no EGL/OSMesa library, or MUJOCO_GL set wrong)."""


def offscreen_rendering_problem() -> str | None:
    """Why this machine cannot render offscreen (cameras), or None when it can."""
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    try:
        renderer = mujoco.Renderer(model, 8, 8)
    except Exception as exc:  # PyOpenGL's NullFunctionError is none of mujoco's errors
        return f"cannot render offscreen with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc}"
    renderer.close()
    return None


class SimJointDevice:
    """A group of MIT-style actuators of one MuJoCo model (see `world._add_mit_actuators`)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str],
                 actuator_prefix: str = "") -> None:
        self._model, self._data = model, data
        self._names = tuple(names)
        self._act = np.array([model.actuator(actuator_prefix + n).id for n in names])
        self._qadr = np.array([model.joint(n).qposadr[0] for n in names])
        self._dadr = np.array([model.joint(n).dofadr[0] for n in names])

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    def read(self) -> JointState:
        d = self._data
        return JointState(d.qpos[self._qadr].copy(), d.qvel[self._dadr].copy(),
                          d.actuator_force[self._act].copy(), float(d.time))

    def write(self, command: MotorCommand) -> None:
        if len(command) != len(self._names):
            raise ValueError(f"command for {len(command)} joints, device has {len(self._names)}")
        fields = (command.position, command.velocity, command.kp, command.kd, command.torque)
        # One sum is finite unless a field holds NaN or inf (or overflows: then the field by
        # field check below decides).
        if not math.isfinite(float(sum(f.sum() for f in fields))) and not all(
                np.all(np.isfinite(f)) for f in fields):
            raise ValueError("motor command holds NaN or inf")
        if min(command.kp.min(), command.kd.min()) < 0:
            raise ValueError("motor gains must be non-negative")
        m, a = self._model, self._act
        m.actuator_gainprm[a, 0] = command.kp
        m.actuator_biasprm[a, 0] = command.kd * command.velocity + command.torque
        m.actuator_biasprm[a, 1] = -command.kp
        m.actuator_biasprm[a, 2] = -command.kd
        self._data.ctrl[a] = command.position

    def faults(self) -> list[Fault]:
        return []  # simulated motors have no firmware to fault

    def clear_fault(self) -> None:
        pass


class SimBaseDevice:
    """The omnidirectional base as a velocity servo on the planar joints.

    The command is in the base frame; `apply` turns it into world-frame joint velocities each
    physics step, as the base's own controller would track it."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str],
                 max_speed: float, gains: tuple[float, float] = (600.0, 150.0)) -> None:
        self._model, self._data = model, data
        self._act = np.array([model.actuator(n).id for n in names])
        self._qadr = np.array([model.joint(n).qposadr[0] for n in names])
        self._dadr = np.array([model.joint(n).dofadr[0] for n in names])
        self._max_speed = max_speed
        self._gains = gains  # damping per axis: translation N·s/m, yaw N·m·s/rad
        self._command = np.zeros(3)

    @property
    def max_speed(self) -> float:
        return self._max_speed

    def read(self) -> BaseState:
        d = self._data
        x, y, yaw = d.qpos[self._qadr]
        vx, vy, wz = d.qvel[self._dadr]
        c, s = math.cos(yaw), math.sin(yaw)
        body = np.array([c * vx + s * vy, -s * vx + c * vy, wz])
        return BaseState(np.array([x, y, yaw]), body, float(d.time))

    def write(self, forward: float, lateral: float, yaw_rate: float) -> None:
        cmd = base_command(forward, lateral, yaw_rate, self._max_speed)
        self._command = cmd

    def faults(self) -> list[Fault]:
        return []

    def clear_fault(self) -> None:
        pass

    def apply(self) -> None:
        yaw = self._data.qpos[self._qadr[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        fwd, lat, yaw_rate = self._command
        target = np.array([c * fwd - s * lat, s * fwd + c * lat, yaw_rate])
        kd = np.array([self._gains[0], self._gains[0], self._gains[1]])
        m, a = self._model, self._act
        m.actuator_gainprm[a, 0] = 0.0
        m.actuator_biasprm[a, 0] = kd * target
        m.actuator_biasprm[a, 1] = 0.0
        m.actuator_biasprm[a, 2] = -kd


class RealtimePacer:
    """Sleeps so that simulated time does not run ahead of the wall clock."""

    def __init__(self, speed: float = 1.0) -> None:
        self._speed = speed
        self._wall0: float | None = None
        self._sim0 = 0.0

    def __call__(self, sim_time: float) -> None:
        now = time.perf_counter()
        if self._wall0 is None or sim_time < self._sim0:
            self._wall0, self._sim0 = now, sim_time
            return
        ahead = (sim_time - self._sim0) / self._speed - (now - self._wall0)
        if ahead > 0:
            time.sleep(ahead)
        elif ahead < -0.25:  # fell far behind (a slow frame): re-anchor instead of racing
            self._wall0, self._sim0 = now, sim_time


class SimBackend:
    """Follower world + leader, one physics step at a time."""

    def __init__(self, robot: RobotDescription, model: mujoco.MjModel,
                 leader: RobotDescription | None = None,
                 leader_model: mujoco.MjModel | None = None,
                 realtime: bool = False) -> None:
        self.robot = robot
        self.model = model
        self.data = mujoco.MjData(model)
        names = robot.actuated_joint_names
        base_names = [b.name for b in robot.base or ()]
        self.follower = SimJointDevice(model, self.data, [n for n in names if n not in base_names])
        self.base = SimBaseDevice(model, self.data, base_names,
                                  max_speed=robot.base[0].velocity if robot.base else 0.0)
        self.leader: SimJointDevice | None = None
        self.hand: SimJointDevice | None = None  # a simulated person's hand on the leader
        self.leader_robot = leader
        self.leader_model = leader_model
        self.leader_data: mujoco.MjData | None = None
        if leader is not None and leader_model is not None:
            if leader_model.opt.timestep != model.opt.timestep:
                raise ValueError("leader and follower must share the physics time step")
            self.leader_data = mujoco.MjData(leader_model)
            self.leader = SimJointDevice(leader_model, self.leader_data,
                                         leader.actuated_joint_names)
            self.hand = SimJointDevice(leader_model, self.leader_data,
                                       leader.actuated_joint_names, HAND_PREFIX)
        self._pacer = RealtimePacer() if realtime else None
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.hold_still()

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def hold_still(self) -> None:
        """Zero every command (used before a reset)."""
        self.follower.write(MotorCommand.torques(np.zeros(len(self.follower.joint_names))))
        self.base.write(0.0, 0.0, 0.0)
        for device in (self.leader, self.hand):
            if device is not None:
                device.write(MotorCommand.torques(np.zeros(len(device.joint_names))))

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.base.apply()
            mujoco.mj_step(self.model, self.data)
            if self.leader_data is not None:
                mujoco.mj_step(self.leader_model, self.leader_data)
        if self._pacer is not None:
            self._pacer(self.time)

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)
        if self.leader_data is not None:
            mujoco.mj_forward(self.leader_model, self.leader_data)

    def set_joint_positions(self, positions: dict[str, float]) -> None:
        """Teleport joints (reset only); velocities are zeroed. Mimic fingers follow."""
        for name, value in positions.items():
            self.data.qpos[self.model.joint(name).qposadr[0]] = value
            mimic = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_mimic")
            if mimic >= 0:
                self.data.qpos[self.model.jnt_qposadr[mimic]] = value
        self.data.qvel[:] = 0.0

    def set_leader_positions(self, positions: dict[str, float]) -> None:
        if self.leader_data is None or self.leader_model is None:
            raise RuntimeError("no leader in this backend")
        for name, value in positions.items():
            self.leader_data.qpos[self.leader_model.joint(name).qposadr[0]] = value
        self.leader_data.qvel[:] = 0.0

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """RGB frame (height, width, 3) uint8 from a named camera, offscreen."""
        key = (height, width)
        renderer = self._renderers.get(key)
        if renderer is None:
            try:
                renderer = mujoco.Renderer(self.model, height, width)
            except Exception as exc:  # no GL library: PyOpenGL raises its own errors
                raise RendererUnavailableError(
                    f"cannot render offscreen with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
                    f"{exc}") from exc
            self._renderers[key] = renderer
        renderer.update_scene(self.data, camera)
        return renderer.render()

    def close(self) -> None:
        for renderer in self._renderers.values():
            # Its GL context may be current on the thread that rendered (EGL binds a context
            # to one thread), which has ended: then it cannot be made current here to be
            # freed, and goes with the process. Closing must not fail for it.
            with contextlib.suppress(Exception):
                renderer.close()
        self._renderers.clear()
