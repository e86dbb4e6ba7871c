"""The conditional 1-D temporal U-Net of diffusion policy (Chi et al. 2023): residual conv
blocks over the action sequence, each modulated by FiLM from the diffusion step and the
observation features."""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / (half - 1))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_ch), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; between them FiLM: per-channel scale and bias from the condition."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int,
                 n_groups: int) -> None:
        super().__init__()
        self.out_ch = out_ch
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block2(scale * self.block1(x) + bias)
        return out + self.residual(x)


class UNetLevel(nn.Module):
    """Two conditional residual blocks at one resolution, then a change of resolution."""

    def __init__(self, block1: ConditionalResidualBlock1D, block2: ConditionalResidualBlock1D,
                 resample: nn.Module) -> None:
        super().__init__()
        self.block1 = block1
        self.block2 = block2
        self.resample: nn.Module = resample

    def forward(self, x: torch.Tensor, cond: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """The features at this resolution (the skip) and them resampled."""
        h = self.block2(self.block1(x, cond), cond)
        return h, self.resample(h)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...],
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int = 128) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(itertools.pairwise(dims))

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()  # of UNetLevel
        for k, (i, o) in enumerate(pairs):
            last = k == len(pairs) - 1
            self.down.append(UNetLevel(
                block(i, o), block(o, o),
                nn.Conv1d(o, o, 3, stride=2, padding=1) if not last else nn.Identity()))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # Every up level upsamples, undoing the downsampling of the levels below the last;
        # the first level's skip is not used (as in Chi et al.'s network).
        for i, o in reversed(pairs[1:]):
            self.up.append(UNetLevel(block(2 * o, i), block(i, i),
                                     nn.ConvTranspose1d(i, i, 4, stride=2, padding=1)))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor,
                global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, action_dim), timestep (B,), global_cond (B, cond) -> (B, T, action_dim).
        T must be divisible by 2 ** (levels - 1)."""
        x = sample.transpose(1, 2)
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        skips = []
        for level in self.down:
            skip, x = level(x, cond)
            skips.append(skip)
        for res in self.mid:
            x = res(x, cond)
        for level in self.up:
            _, x = level(torch.cat([x, skips.pop()], dim=1), cond)
        return self.final(x).transpose(1, 2)
