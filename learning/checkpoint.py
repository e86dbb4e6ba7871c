"""A trained policy on disk: one `torch.save` of plain data (tensors, lists, dicts, strings),
so it loads with ``weights_only=True`` (no pickled code runs) and without any of the
training code's state.

Keys: format, version, policy_config, train_config, state_dict (the EMA weights),
normalizer, layout (observation columns, action size, fps), robot (action names and joint
limits), training (episode ids, seed, steps, loss curve, timings).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learning.config import PolicyConfig, TrainConfig
from learning.dataset import Layout
from learning.diffusion import DiffusionPolicyModel
from learning.normalize import Normalizer

FORMAT = "robocopilot.diffusion_policy"
VERSION = 1


class CheckpointError(Exception):
    """A file that is not a readable checkpoint of this format."""


@dataclass(frozen=True)
class RobotLayout:
    """The robot's action: joint targets then base velocities, and the joints' limits."""

    action_names: tuple[str, ...]
    joint_lower: np.ndarray
    joint_upper: np.ndarray

    @classmethod
    def follower(cls) -> RobotLayout:
        from control.robot import models
        from control.tasks.base import ActionLayout

        robot = models.follower()
        layout = ActionLayout.for_robot(robot)
        limits = robot.joint_limits()
        return cls(layout.names, np.array([limits[n].lower for n in layout.joint_names]),
                   np.array([limits[n].upper for n in layout.joint_names]))

    @property
    def arm_indices(self) -> list[int]:
        """Action entries of the arm joints (not grippers, torso or base)."""
        joints = self.action_names[:len(self.joint_lower)]
        return [i for i, n in enumerate(joints)
                if not n.endswith("_gripper") and n != "torso_lift"]

    def arm_indices_of(self, side: str) -> list[int]:
        """The arm joints of one side (`control.robot.description.ARM_SIDES`)."""
        return [i for i in self.arm_indices if self.action_names[i].startswith(f"{side}_")]

    def to_dict(self) -> dict[str, Any]:
        return {"action_names": list(self.action_names),
                "joint_lower": self.joint_lower.tolist(), "joint_upper": self.joint_upper.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotLayout:
        return cls(tuple(d["action_names"]), np.asarray(d["joint_lower"], float),
                   np.asarray(d["joint_upper"], float))


@dataclass
class Checkpoint:
    policy_config: PolicyConfig
    train_config: TrainConfig
    state_dict: dict[str, torch.Tensor]
    normalizer: Normalizer
    layout: Layout
    robot: RobotLayout
    training: dict[str, Any]

    def build_model(self, device: str = "cpu") -> DiffusionPolicyModel:
        model = DiffusionPolicyModel(self.policy_config, self.layout.obs_dim,
                                     self.layout.action_size)
        try:
            model.load_state_dict(self.state_dict)
        except RuntimeError as e:
            raise CheckpointError(f"weights do not fit the stored config: {e}") from e
        return model.to(device).eval()

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION,
                "policy_config": self.policy_config.to_dict(),
                "train_config": self.train_config.to_dict(),
                "state_dict": {k: v.detach().cpu() for k, v in self.state_dict.items()},
                "normalizer": self.normalizer.to_dict(), "layout": self.layout.to_dict(),
                "robot": self.robot.to_dict(), "training": self.training}


def atomic_torch_save(obj: Any, path: Path) -> None:
    """Write beside the target and rename: a crash never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(checkpoint: Checkpoint, path: Path) -> Path:
    atomic_torch_save(checkpoint.to_dict(), path)
    return Path(path)


def load_checkpoint(path: Path) -> Checkpoint:
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except Exception as e:  # torch raises many kinds for a truncated or foreign file
        raise CheckpointError(f"{path} is not a readable checkpoint: {e}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')}, "
                              f"this code reads {VERSION}")
    try:
        return Checkpoint(PolicyConfig.from_dict(data["policy_config"]),
                          TrainConfig.from_dict(data["train_config"]), data["state_dict"],
                          Normalizer.from_dict(data["normalizer"]),
                          Layout.from_dict(data["layout"]), RobotLayout.from_dict(data["robot"]),
                          dict(data["training"]))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: malformed checkpoint ({type(e).__name__}: {e})") from e
