"""The diffusion policy network (Chi et al. 2023): observation encoder + conditional 1-D
U-Net, trained with DDPM epsilon prediction and sampled with DDIM; and its EMA."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from learning.config import PolicyConfig
from learning.encoders import ObservationEncoder
from learning.schedulers import DDIMScheduler, DDPMScheduler
from learning.unet import ConditionalUnet1D


class DiffusionPolicyModel(nn.Module):
    def __init__(self, config: PolicyConfig, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.config, self.obs_dim, self.action_dim = config, obs_dim, action_dim
        self.encoder = ObservationEncoder(obs_dim, config.lowdim_feature_dim, config.cameras,
                                          config.image_channels, config.image_keypoints,
                                          config.image_feature_dim, config.obs_horizon,
                                          config.image_encoder, config.image_crop)
        self.unet = ConditionalUnet1D(action_dim, self.encoder.out_dim, config.down_dims,
                                      config.kernel_size, config.n_groups, config.step_embed_dim)
        self.noise_scheduler = DDPMScheduler(config.num_train_timesteps)
        self.sampler = DDIMScheduler(config.num_train_timesteps)

    def loss(self, obs: torch.Tensor, images: dict[str, torch.Tensor], actions: torch.Tensor,
             weights: torch.Tensor, generator: torch.Generator,
             action_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted epsilon-prediction MSE of one batch; noise and steps from ``generator``
        so a training run is reproducible. ``action_mask`` (B, Tp): the chunk's actions that
        count (a dropped blend step's do not); None: all of them. A step left out is no regression
        target, but its noised value still enters the network beside the others, as LeRobot's
        diffusion policy treats padded actions."""
        cond = self.encoder(obs, images)
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        t = torch.randint(0, self.config.num_train_timesteps, (len(actions),),
                          generator=generator, device=actions.device)
        noisy = self.noise_scheduler.add_noise(actions, noise, t)
        pred = self.unet(noisy, t, cond)
        error = F.mse_loss(pred, noise, reduction="none")
        if action_mask is None:
            per_sample = error.mean(dim=(1, 2))
        else:
            mask = action_mask.to(error.dtype)
            per_sample = (error.mean(dim=2) * mask).sum(dim=1) / mask.sum(dim=1).clamp_min(1.0)
        return (per_sample * weights).sum() / weights.sum()

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, images: dict[str, torch.Tensor],
               generator: torch.Generator | Sequence[torch.Generator],
               num_inference_steps: int | None = None,
               scheduler: DDPMScheduler | None = None,
               prefix: torch.Tensor | None = None,
               prefix_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised action chunks (B, pred_horizon, action_dim) by reverse diffusion (DDIM
        unless another scheduler is given). ``generator`` may be one per equal share of the
        rows (requests of several episodes in one batch): each share's noise then comes from
        its own generator exactly as if it had been sampled alone.

        ``prefix`` (B, pred_horizon, action_dim) with ``prefix_weight`` (pred_horizon,) in
        [0, 1]: inpainting (real-time chunking's committed actions). At every step the
        predicted clean chunk is pulled to the prefix by its weight before the step is
        taken, so the network denoises a chunk that agrees with it: where the weight is 1
        the chunk comes out equal to the prefix, where it falls off the chunk joins it."""
        scheduler = scheduler or self.sampler
        generators = [generator] if isinstance(generator, torch.Generator) else list(generator)
        if not generators or len(obs) % len(generators):
            raise ValueError(f"{len(obs)} rows do not split over {len(generators)} generators")
        share = (len(obs) // len(generators), self.config.pred_horizon, self.action_dim)

        def randn() -> torch.Tensor:
            return torch.cat([torch.randn(share, generator=g, device=obs.device)
                              for g in generators])

        guide = None
        if prefix is not None:
            if prefix_weight is None or prefix.shape != (len(obs), *share[1:]) or \
                    prefix_weight.shape != (share[1],):
                raise ValueError(f"a prefix of shape {(len(obs), *share[1:])} needs a weight "
                                 f"per step ({share[1]},)")
            w = prefix_weight.to(prefix.dtype).view(1, -1, 1)

            def guide(x0: torch.Tensor) -> torch.Tensor:
                return w * prefix + (1 - w) * x0

        cond = self.encoder(obs, images)
        x = randn()
        for t in scheduler.timesteps(num_inference_steps or self.config.num_inference_steps):
            steps = torch.full((len(obs),), t, device=obs.device, dtype=torch.long)
            eps = self.unet(x, steps, cond)
            x = scheduler.step(eps, t, x, randn(), guide)
        return x


class EMA:
    """Exponential moving average of the weights, with the warm-up of Chi et al.'s EMAModel
    (decay 1 - (1 + step)^-0.75, capped): early steps follow the model closely."""

    def __init__(self, model: DiffusionPolicyModel, max_decay: float = 0.9999,
                 power: float = 0.75) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.max_decay, self.power = max_decay, power
        self.updates = 0

    def decay(self) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + self.updates) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for ema_p, p in zip(self.model.parameters(), model.parameters(), strict=True):
            ema_p.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for ema_b, b in zip(self.model.buffers(), model.buffers(), strict=True):
            ema_b.copy_(b)
        self.updates += 1
