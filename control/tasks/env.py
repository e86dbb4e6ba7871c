"""A task in the simulation as an environment: reset(seed, split), step(action).

The action is follower joint targets plus a base velocity (`ActionLayout`); the env tracks
the targets with the motors' own PD plus Pinocchio gravity feed-forward, interpolating each
control period at the physics rate, exactly as the control loop does on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.core.bilateral import FollowerGains, tracking_command
from control.core.timing import Timing, physics_steps
from control.robot import models
from control.robot.description import RobotDescription
from control.robot.dynamics import RobotModel
from control.sim import world
from control.sim.backend import SimBackend
from control.tasks.base import ActionLayout, Observation, Split, Task


@dataclass(frozen=True)
class EnvConfig:
    # Actions every policy period (the session passes its own: control.core.timing).
    timing: Timing = field(default_factory=Timing)
    image_size: tuple[int, int] | None = None  # (height, width) of wrist images; None: none
    realtime: bool = False  # pace simulated time to the wall clock (a person in the loop)
    gains: FollowerGains = field(default_factory=FollowerGains)  # the controller's
    world: world.WorldConfig = field(default_factory=world.WorldConfig)


def default_config() -> EnvConfig:
    return EnvConfig()


@dataclass(frozen=True)
class StepResult:
    observation: Observation
    subtasks: tuple[bool, ...]  # latched in order (CALVIN rule: a failed one fails the rest)
    success: bool
    done: bool


class TaskEnv:
    def __init__(self, task: Task, config: EnvConfig | None = None,
                 robot: RobotDescription | None = None, with_leader: bool = False) -> None:
        """``with_leader``: also simulate the leader device (for the control process, which
        drives the robot through it; `step` itself never uses it)."""
        self.task = task
        self.config = config or default_config()
        self.robot = robot or models.follower()
        model = world.follower_world(self.robot, task.build, self.config.world)
        leader = models.leader() if with_leader else None
        leader_model = world.leader_world(leader, self.config.world) if leader else None
        self.sim = SimBackend(self.robot, model, leader, leader_model,
                              realtime=self.config.realtime)
        self.layout = ActionLayout.for_robot(self.robot)
        if self.layout.joint_names != self.sim.follower.joint_names:
            raise RuntimeError("action layout and follower device disagree on joint order")
        self.dynamics = RobotModel(self.robot, self.layout.joint_names)
        self.substeps = physics_steps(self.config.timing.policy_period, self.sim.timestep)
        self._kp, self._kd = self.config.gains.per_joint(
            self.layout.joint_names, [j.suffix for j in self.robot.arm.joints])
        limits = self.robot.joint_limits()
        self._lower = np.array([limits[n].lower for n in self.layout.joint_names])
        self._upper = np.array([limits[n].upper for n in self.layout.joint_names])
        self._target = np.zeros(len(self.layout.joint_names))
        self._progress: list[bool] = []
        self.steps = 0
        self.episode: dict[str, object] = {}

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper limits of the action's joint targets."""
        return self._lower, self._upper

    def reset(self, seed: int, split: Split = "train") -> Observation:
        rng = np.random.default_rng(seed)
        self.sim.data.qpos[:] = self.sim.model.qpos0
        self.sim.data.qvel[:] = 0.0
        self.sim.data.time = 0.0
        if self.sim.leader_data is not None and self.sim.leader_model is not None:
            self.sim.leader_data.qpos[:] = self.sim.leader_model.qpos0
            self.sim.leader_data.qvel[:] = 0.0
            self.sim.leader_data.time = 0.0
        self.sim.hold_still()
        self.episode = {"seed": seed, "split": split, **self.task.reset(self.sim, rng, split)}
        self.sim.forward()
        self._target = self.sim.follower.read().position.copy()
        self._progress = [False] * len(self.task.subtask_names)
        self.steps = 0
        return self.observe()

    def observe(self) -> Observation:
        joints = self.sim.follower.read()
        base = self.sim.base.read()
        images = {}
        if self.config.image_size is not None:
            h, w = self.config.image_size
            images = {c.name: self.sim.render(c.name, h, w) for c in self.robot.cameras}
        return Observation(joints.stamp, joints.position, joints.velocity, base.pose,
                           base.velocity, self.task.objects(self.sim), images)

    def step(self, action: np.ndarray) -> StepResult:
        action = np.asarray(action, float)
        if action.shape != (self.layout.size,):
            raise ValueError(f"action must have {self.layout.size} values, got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action holds NaN or inf")
        goal = np.clip(self.layout.joints(action), self._lower, self._upper)
        start = self._target
        velocity = (goal - start) / self.config.timing.policy_period
        self.sim.base.write(*self.layout.base(action))
        for k in range(1, self.substeps + 1):
            target = start + (goal - start) * (k / self.substeps)
            q = self.sim.follower.read().position
            self.sim.follower.write(tracking_command(target, velocity, self._kp, self._kd,
                                                     self.dynamics.gravity(q)))
            self.sim.step()
        self._target = goal
        self.steps += 1
        progress = self.update_progress()
        success = all(progress)
        done = success or self.steps >= self.task.max_steps
        return StepResult(self.observe(), progress, success, done)

    def update_progress(self) -> tuple[bool, ...]:
        """Latch the subtasks that hold now, in order (a later one counts only after all
        earlier ones), and return the progress so far."""
        status = self.task.subtask_status(self.sim)
        for i, ok in enumerate(status):
            if ok and all(self._progress[:i]):
                self._progress[i] = True
        return tuple(self._progress)

    def perturb(self, rng: np.random.Generator) -> str:
        """Push a free object or an arm with a velocity kick: the disturbance a closed-loop
        expert must recover from. Returns what was pushed."""
        bodies = self.task.movable_bodies()
        if bodies and rng.random() < 0.5:
            name = bodies[int(rng.integers(len(bodies)))]
            joint = self.sim.model.body(name).jntadr[0]
            dadr = self.sim.model.jnt_dofadr[joint]
            kick = rng.normal(0.0, 1.0, 3)
            kick[2] = abs(kick[2]) * 0.5
            norm = max(float(np.linalg.norm(kick)), 1e-9)
            self.sim.data.qvel[dadr:dadr + 3] += 0.4 * kick / norm
            return name
        side = ("left", "right")[int(rng.integers(2))]
        for joint_name in self.robot.arm_joint_names(side)[:4]:
            dof = self.sim.model.joint(joint_name).dofadr[0]
            self.sim.data.qvel[dof] += rng.normal(0.0, 0.6)
        return f"{side}_arm"
