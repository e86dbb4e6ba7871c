"""What every task provides, and the action/observation layout shared by experts and policies.

A task adds its furniture and objects to the MuJoCo world, places them on a seeded reset
(train and held-out test placements), reports its object state and its ordered subtasks, and
has a closed-loop scripted expert. Tasks are pure with respect to the wall clock: time is the
simulation's.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import ClassVar, Literal, Protocol

import mujoco
import numpy as np

from control.robot.description import RobotDescription
from control.sim.backend import SimBackend

Split = Literal["train", "test"]
BASE_COMMANDS = ("base_forward", "base_lateral", "base_yaw_rate")


@dataclass(frozen=True)
class ActionLayout:
    """An action: follower joint targets (arms, grippers, torso) then a base velocity command.
    This is what an expert, a policy and a person on the leader all produce."""

    joint_names: tuple[str, ...]
    base_names: tuple[str, ...] = BASE_COMMANDS

    @classmethod
    def for_robot(cls, robot: RobotDescription) -> ActionLayout:
        base = {b.name for b in robot.base or ()}
        return cls(tuple(n for n in robot.actuated_joint_names if n not in base))

    @property
    def names(self) -> tuple[str, ...]:
        return self.joint_names + self.base_names

    @property
    def size(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def joints(self, action: np.ndarray) -> np.ndarray:
        return action[: len(self.joint_names)]

    def base(self, action: np.ndarray) -> np.ndarray:
        return action[len(self.joint_names):]


@dataclass
class Observation:
    """What the robot knows at one control step. ``objects`` is the task's object state, in
    the task's fixed order (poses are position + quaternion w, x, y, z)."""

    time: float
    joint_position: np.ndarray
    joint_velocity: np.ndarray
    base_pose: np.ndarray
    base_velocity: np.ndarray
    objects: dict[str, np.ndarray]
    images: dict[str, np.ndarray] = field(default_factory=dict)

    def low_dim(self) -> np.ndarray:
        """The flat low-dimensional observation a policy sees (robot state + object state)."""
        return np.concatenate([self.joint_position, self.base_pose,
                               *(np.atleast_1d(v) for v in self.objects.values())])


class Expert(Protocol):
    """A closed-loop scripted expert: decides from the current observation alone (plus what
    it can re-derive from it), so it can take over from any state.

    ``on_path``: whether its last action starts where a demonstration's would, at or past
    its subtask's approach or pre-grasp state; a person who took over from a policy that
    went astray has recovered once there, and corrects from then on."""

    on_path: bool

    def act(self, obs: Observation) -> np.ndarray: ...


class Task(abc.ABC):
    name: ClassVar[str]
    subtask_names: ClassVar[tuple[str, ...]]

    @abc.abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add furniture and objects to the world spec (robot already in it)."""

    @abc.abstractmethod
    def reset(self, sim: SimBackend, rng: np.random.Generator, split: Split) -> dict[str, object]:
        """Place robot and objects for a new episode; return what describes the episode
        (placement, task type) for the record."""

    @abc.abstractmethod
    def objects(self, sim: SimBackend) -> dict[str, np.ndarray]:
        """Object state for the observation."""

    @abc.abstractmethod
    def subtask_status(self, sim: SimBackend) -> tuple[bool, ...]:
        """Whether each subtask's condition holds right now (the env latches them in order)."""

    @abc.abstractmethod
    def expert(self, robot: RobotDescription) -> Expert:
        """A fresh closed-loop expert for this task."""

    @property
    @abc.abstractmethod
    def max_steps(self) -> int:
        """Episode length limit in control steps."""

    # Control steps between which a `--perturb` run pushes something: mid-task for the expert.
    perturb_window: ClassVar[tuple[int, int]] = (10, 40)

    def movable_bodies(self) -> tuple[str, ...]:
        """Bodies a perturbation may push (free objects)."""
        return ()


def body_pose(sim: SimBackend, name: str) -> np.ndarray:
    body = sim.data.body(name)
    return np.concatenate([body.xpos, body.xquat])


def set_free_body(sim: SimBackend, name: str, pos: np.ndarray, yaw: float = 0.0,
                  quat: np.ndarray | None = None) -> None:
    """Place a body with a free joint at ``pos`` rotated ``yaw`` about z (or to the
    quaternion ``quat``, w x y z), at rest."""
    joint = sim.model.body(name).jntadr[0]
    qadr, dadr = sim.model.jnt_qposadr[joint], sim.model.jnt_dofadr[joint]
    sim.data.qpos[qadr:qadr + 3] = pos
    q = (np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) if quat is None
         else np.asarray(quat, dtype=float) / np.linalg.norm(quat))
    sim.data.qpos[qadr + 3:qadr + 7] = q
    sim.data.qvel[dadr:dadr + 6] = 0.0


def yaw_of(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
