"""A trained checkpoint as a `control.policy.runner.Policy`: observation history in, action chunk
in the robot's action layout out (denormalised, joints within their limits)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from control.robot.description import ARM_SIDES
from control.tasks.base import Observation
from learning.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from learning.config import resolve_device
from learning.dataset import OBJECT_PREFIX, DatasetError, resize_frames


class DiffusionPolicy:
    def __init__(self, checkpoint: Checkpoint, num_inference_steps: int | None = None,
                 device: str = "auto", seed: int = 0, doubt_samples: int = 1) -> None:
        """``doubt_samples`` > 1: sample that many chunks for each observation (one batch)
        and report their spread as `last_doubt`; the first is the one executed."""
        if doubt_samples < 1:
            raise ValueError(f"doubt_samples must be at least 1, got {doubt_samples}")
        self.doubt_samples = doubt_samples
        self.last_doubt: float | None = None
        self.last_doubt_arm: str | None = None  # the arm whose samples spread most
        self.checkpoint = checkpoint
        self.device = resolve_device(device)
        self.model = checkpoint.build_model(self.device)
        self.config = checkpoint.policy_config
        self.num_inference_steps = num_inference_steps or self.config.num_inference_steps
        # Validates the step count now rather than at the first chunk.
        self.model.sampler.timesteps(self.num_inference_steps)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self._lower = checkpoint.robot.joint_lower
        self._upper = checkpoint.robot.joint_upper

    @property
    def obs_horizon(self) -> int:
        return self.config.obs_horizon

    @property
    def observation(self) -> str:
        """What it observes (learning.config.OBSERVATIONS): a "state" policy reads the
        simulator's object poses, which only a simulation has."""
        return self.config.obs

    def reseed(self, seed: int) -> None:
        """Restart the sampler's noise (an episode's chunks then depend on its seed alone)."""
        self.generator.manual_seed(seed)

    @property
    def action_horizon(self) -> int:
        """Actions executed from a chunk before replanning (the runner reads this)."""
        return self.config.action_horizon

    @property
    def action_dt(self) -> float:
        return 1.0 / self.checkpoint.layout.fps

    def _low_dim(self, obs: Observation) -> np.ndarray:
        """The observation as the episodes' columns name it, one row, in the layout's order
        (hand features derived as training derived them: `Layout.rows`)."""
        columns = {"follower_position": obs.joint_position, "base_pose": obs.base_pose,
                   **{OBJECT_PREFIX + k: v for k, v in obs.objects.items()}}
        rows = {k: np.asarray(v, np.float64).reshape(1, -1) for k, v in columns.items()}
        try:
            return self.checkpoint.layout.rows(rows)[0]
        except DatasetError as e:
            raise ValueError(str(e)) from None

    def infer(self, history: Sequence[Observation]) -> np.ndarray:
        chunks = self._sample_many([(history, self.generator)])[0]
        self._doubt_of(chunks)
        return np.asarray(chunks[0])

    def _doubt_of(self, chunks: np.ndarray) -> None:
        """The spread of the samples (K, H, A) as `last_doubt`, and the arm whose actions
        spread most as `last_doubt_arm` (what a help request names)."""
        if len(chunks) < 2:
            self.last_doubt, self.last_doubt_arm = None, None
            return
        robot, horizon = self.checkpoint.robot, self.config.action_horizon
        self.last_doubt = doubt(chunks, robot.arm_indices, horizon)
        self.last_doubt_arm = max(ARM_SIDES, key=lambda side: doubt(
            chunks, robot.arm_indices_of(side), horizon))

    def infer_with_prefix(self, history: Sequence[Observation], prefix: np.ndarray,
                          weights: np.ndarray) -> np.ndarray:
        """A chunk that agrees with ``prefix``, the actions (k, action size) already
        committed from this chunk's first instant on, each as much as its weight in [0, 1]
        says (real-time chunking; control.policy.chunking): the network inpaints them.
        With several doubt samples, each inpaints the same prefix, and the doubt is their
        spread over the actions after the committed ones (where they are free to differ)."""
        horizon = self.config.pred_horizon
        k = min(len(prefix), horizon)
        if k == 0 or len(weights) < k:
            raise ValueError(f"a prefix of {len(prefix)} actions needs as many weights, "
                             f"got {len(weights)}")
        normalizer = self.checkpoint.normalizer
        target = np.empty((horizon, prefix.shape[1]))
        target[:k] = normalizer.action.normalize(np.asarray(prefix[:k], np.float64))
        target[k:] = target[k - 1]  # weighs nothing: any value
        weight = np.zeros(horizon)
        weight[:k] = np.clip(weights[:k], 0.0, 1.0)
        obs, frames = self._inputs(history)
        samples = self.doubt_samples
        images = {cam: frames[cam].expand(samples, *frames[cam].shape[1:]).to(self.device)
                  for cam in self.config.cameras}
        with torch.inference_mode():
            sample = self.model.sample(
                torch.from_numpy(obs)[None].expand(samples, -1, -1).to(self.device), images,
                self.generator, self.num_inference_steps,
                prefix=torch.from_numpy(target).float()[None].expand(samples, -1, -1).to(
                    self.device),
                prefix_weight=torch.from_numpy(weight).float().to(self.device))
        chunks = normalizer.action.denormalize(sample.double().cpu().numpy())
        joints = len(self._lower)
        chunks[..., :joints] = np.clip(chunks[..., :joints], self._lower, self._upper)
        committed = int((weight >= 1.0).sum())
        # Over the actions after the committed ones, where the samples are free to differ.
        self._doubt_of(chunks[:, committed:] if committed < horizon else chunks[:1])
        return np.asarray(chunks[0])

    def infer_many(self, requests: Sequence[tuple[Sequence[Observation], torch.Generator]]
                   ) -> list[tuple[np.ndarray, float | None]]:
        """One forward pass for the observation histories of several episodes, each
        sampled with its own generator (as `infer` would have sampled it alone, up to the
        floating-point order of the batched pass): their chunks and doubts, in order."""
        k = self.doubt_samples
        return [(c[0], doubt(c, self.checkpoint.robot.arm_indices, self.config.action_horizon)
                 if k > 1 else None) for c in self._sample_many(requests)]

    def _sample_many(self, requests: Sequence[tuple[Sequence[Observation], torch.Generator]]
                     ) -> np.ndarray:
        """``doubt_samples`` chunks for each request, one forward pass: (R, K, H, A),
        denormalised, joints clipped to their limits."""
        inputs = [self._inputs(history) for history, _ in requests]
        k = self.doubt_samples
        x = torch.cat([torch.from_numpy(obs)[None].expand(k, -1, -1) for obs, _ in inputs])
        images = {cam: torch.cat([frames[cam].expand(k, *frames[cam].shape[1:])
                                  for _, frames in inputs]).to(self.device)
                  for cam in self.config.cameras}
        with torch.inference_mode():
            sample = self.model.sample(x.to(self.device), images,
                                       [g for _, g in requests], self.num_inference_steps)
        chunks = self.checkpoint.normalizer.action.denormalize(
            sample.double().cpu().numpy()).reshape(len(requests), k, *sample.shape[1:])
        joints = len(self._lower)
        chunks[..., :joints] = np.clip(chunks[..., :joints], self._lower, self._upper)
        return np.asarray(chunks)

    def _inputs(self, history: Sequence[Observation]
                ) -> tuple[np.ndarray, dict[str, torch.Tensor]]:
        """One history as the network takes it: normalised low-dim rows (obs_horizon, D)
        and each camera's frames (1, obs_horizon, C, H, W) in [0, 1]."""
        if not history:
            raise ValueError("empty observation history")
        # At an episode's start the history is short: repeat its oldest observation, as the
        # training windows pad.
        steps = list(history)[-self.obs_horizon:]
        steps = [steps[0]] * (self.obs_horizon - len(steps)) + steps
        normalizer = self.checkpoint.normalizer
        obs = np.stack([normalizer.obs.normalize(self._low_dim(o)) for o in steps])
        images = {}
        size = self.config.image_size
        for cam in self.config.cameras:
            if any(cam not in o.images for o in steps):
                raise ValueError(f"observation has no image from camera {cam!r}")
            assert size is not None  # a config with cameras has an image size
            frames = resize_frames(np.stack([o.images[cam] for o in steps]), size)
            images[cam] = torch.from_numpy(frames).float().div(255.0)[None]
        return obs, images


def doubt(chunks: np.ndarray, arm_indices: Sequence[int], horizon: int) -> float:
    """The spread of several chunks sampled for one observation, (K, H, A): over the
    actions that will run (the first ``horizon``), the mean of the largest per-joint
    standard deviation among the arm joints, in rad. Where the demonstrations agreed the
    samples agree; where the policy has not seen the like, they scatter."""
    executed = chunks[:, :horizon][..., list(arm_indices)]
    return float(executed.std(axis=0).max(axis=-1).mean())


def load_policy(checkpoint_path: Path, num_inference_steps: int | None = None,
                device: str = "auto", seed: int = 0, doubt_samples: int = 1
                ) -> DiffusionPolicy:
    """The checkpoint as a policy the control process runs (`control.policy.runner.Policy`)."""
    checkpoint = load_checkpoint(checkpoint_path)
    if checkpoint.layout.action_size != len(checkpoint.robot.action_names):
        raise CheckpointError(f"{checkpoint_path}: action size {checkpoint.layout.action_size} "
                              f"does not match its robot layout")
    return DiffusionPolicy(checkpoint, num_inference_steps, device, seed, doubt_samples)
