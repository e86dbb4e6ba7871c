"""DDPM training noise and DDPM / DDIM sampling steps (Ho et al. 2020, Song et al. 2021),
epsilon prediction, with the squaredcos_cap_v2 schedule diffusion policy uses.

`step(..., noise=None)` returns the mean of the reverse step; with ``noise`` it adds the
step's standard deviation times that noise, so two schedulers can be compared on the same
draw.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

# Edits a step's predicted clean sample before the step is taken from it.
Guide = Callable[[torch.Tensor], torch.Tensor]


def squaredcos_cap_v2(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas from the cosine alpha-bar of Nichol & Dhariwal 2021, capped near t = T."""
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
             for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float64)


class DDPMScheduler:
    def __init__(self, num_train_timesteps: int = 100, clip_sample: bool = True) -> None:
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.betas = squaredcos_cap_v2(num_train_timesteps)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ac = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        shape = (-1,) + (1,) * (x0.ndim - 1)
        return ac.sqrt().view(shape) * x0 + (1 - ac).sqrt().view(shape) * noise

    def predict_x0(self, eps: torch.Tensor, t: int, sample: torch.Tensor) -> torch.Tensor:
        ac = float(self.alphas_cumprod[t])
        x0 = (sample - math.sqrt(1 - ac) * eps) / math.sqrt(ac)
        # Normalised actions live in [-1, 1]; clipping keeps early, noisy steps in range.
        return x0.clamp(-1.0, 1.0) if self.clip_sample else x0

    def timesteps(self, num_inference_steps: int | None = None) -> list[int]:
        return list(range(self.num_train_timesteps - 1, -1, -1))

    def step(self, eps: torch.Tensor, t: int, sample: torch.Tensor,
             noise: torch.Tensor | None = None, guide: Guide | None = None) -> torch.Tensor:
        """One reverse step; ``guide`` edits the predicted clean sample first (inpainting:
        `DiffusionPolicyModel.sample`'s prefix)."""
        ac_t = float(self.alphas_cumprod[t])
        ac_prev = float(self.alphas_cumprod[t - 1]) if t > 0 else 1.0
        beta_t = float(self.betas[t])
        x0 = self.predict_x0(eps, t, sample)
        if guide is not None:
            x0 = guide(x0)
        mean = (math.sqrt(ac_prev) * beta_t / (1 - ac_t)) * x0 + (
            math.sqrt(1 - beta_t) * (1 - ac_prev) / (1 - ac_t)) * sample
        if noise is None or t == 0:
            return mean
        variance = max((1 - ac_prev) / (1 - ac_t) * beta_t, 1e-20)  # "fixed_small"
        return mean + math.sqrt(variance) * noise


class DDIMScheduler(DDPMScheduler):
    """Deterministic (eta = 0) by default: few steps, same trained network."""

    def __init__(self, num_train_timesteps: int = 100, clip_sample: bool = True,
                 eta: float = 0.0) -> None:
        super().__init__(num_train_timesteps, clip_sample)
        self.eta = eta
        self._stride = 1

    def timesteps(self, num_inference_steps: int | None = None) -> list[int]:
        steps = num_inference_steps or self.num_train_timesteps
        if not 1 <= steps <= self.num_train_timesteps:
            raise ValueError(f"DDIM steps must lie in 1..{self.num_train_timesteps}, got {steps}")
        self._stride = self.num_train_timesteps // steps
        # "leading" spacing: 0, stride, 2·stride, … walked from the top down.
        return [i * self._stride for i in range(steps)][::-1]

    def step(self, eps: torch.Tensor, t: int, sample: torch.Tensor,
             noise: torch.Tensor | None = None, guide: Guide | None = None) -> torch.Tensor:
        prev = t - self._stride
        ac_t = float(self.alphas_cumprod[t])
        ac_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        x0 = self.predict_x0(eps, t, sample)
        if guide is not None:
            x0 = guide(x0)
        # Epsilon consistent with the (clipped) x0: with eta = 1 and every step this is the
        # DDPM posterior exactly.
        eps = (sample - math.sqrt(ac_t) * x0) / math.sqrt(1 - ac_t)
        variance = (1 - ac_prev) / (1 - ac_t) * (1 - ac_t / ac_prev)
        std = self.eta * math.sqrt(max(variance, 0.0))
        mean = math.sqrt(ac_prev) * x0 + math.sqrt(max(1 - ac_prev - std**2, 0.0)) * eps
        if noise is None or std == 0.0:
            return mean
        return mean + std * noise
