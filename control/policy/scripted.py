"""The task expert wrapped as a `Policy`, optionally degraded on purpose.

Before any policy is trained (and in tests of take-over and DAgger mechanics), the control
process needs a pi_i that is mostly right and sometimes wrong in a reproducible way: this is
the task's scripted expert with seeded "bad spells" (a bias on the arm joints for a few
steps) and optional noise, served as short constant chunks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from control.robot.description import ARM_SIDES, RobotDescription
from control.tasks.base import ActionLayout, Observation, Task


@dataclass(frozen=True)
class Degradation:
    spell_probability: float = 0.0  # chance per inference that a bad spell starts
    spell_length: int = 10  # inferences a bad spell lasts
    spell_bias: float = 0.5  # rad added to the arm joints during a spell
    noise: float = 0.0  # rad, Gaussian, on every arm joint, always


class ExpertPolicy:
    obs_horizon = 1
    observation = "state"  # the task's expert reads the simulator's object poses

    def __init__(self, task: Task, robot: RobotDescription, action_dt: float = 0.05,
                 degradation: Degradation | None = None, seed: int = 0) -> None:
        self.task = task
        self.robot = robot
        self._action_dt = action_dt
        self.degradation = degradation or Degradation()
        self.layout = ActionLayout.for_robot(robot)
        self._arm = np.array([self.layout.index(n) for s in ARM_SIDES
                              for n in robot.arm_joint_names(s)])
        self._rng = np.random.default_rng(seed)
        self._expert = task.expert(robot)
        self._spell_left = 0
        self._spell_sign = np.ones(len(self._arm))
        limits = robot.joint_limits()
        names = self.layout.joint_names
        self._lower = np.array([limits[n].lower for n in names])
        self._upper = np.array([limits[n].upper for n in names])

    @property
    def action_dt(self) -> float:
        return self._action_dt

    def infer(self, history: Sequence[Observation]) -> np.ndarray:
        action = self._expert.act(history[-1])
        d = self.degradation
        if self._spell_left == 0 and self._rng.random() < d.spell_probability:
            self._spell_left = d.spell_length
            self._spell_sign = self._rng.choice([-1.0, 1.0], len(self._arm))
        if self._spell_left > 0:
            self._spell_left -= 1
            action[self._arm] += d.spell_bias * self._spell_sign
        if d.noise > 0:
            action[self._arm] += self._rng.normal(0.0, d.noise, len(self._arm))
        # Wrong, but a valid command: the runner's limit check is for broken policies.
        joints = len(self._lower)
        action[:joints] = np.clip(action[:joints], self._lower, self._upper)
        # The expert replans every step; a chunk spans a few periods so that a request
        # still in flight never leaves the loop without an action.
        return np.repeat(action[None], 4, axis=0)
