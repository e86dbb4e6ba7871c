"""Observation encoders written in torch (no downloaded weights): an MLP over the low-dim
state, and per camera a ResNet-18-style CNN with GroupNorm (BatchNorm misbehaves with the
small batches and EMA of diffusion policy) and spatial-softmax keypoints."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(out_ch)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                          _group_norm(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(out)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of K learned keypoints (Levine et al. 2016)."""

    def __init__(self, in_ch: int, keypoints: int) -> None:
        super().__init__()
        self.project = nn.Conv2d(in_ch, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        logits = self.project(x).flatten(2)  # (B, K, H·W)
        attention = logits.softmax(dim=-1)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (H·W, 2)
        return (attention @ coords).reshape(b, -1)  # (B, 2K)


class ResNetImageEncoder(nn.Module):
    """ResNet-18 layout (stem, four stages of two basic blocks) at configurable widths."""

    def __init__(self, channels: tuple[int, ...], keypoints: int, out_dim: int) -> None:
        super().__init__()
        c0 = channels[0]
        layers: list[nn.Module] = [nn.Conv2d(3, c0, 7, 2, 3, bias=False), _group_norm(c0),
                                   nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
        prev = c0
        for k, ch in enumerate(channels):
            stride = 1 if k == 0 else 2
            layers += [BasicBlock(prev, ch, stride), BasicBlock(ch, ch, 1)]
            prev = ch
        self.backbone = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(prev, keypoints)
        self.out = nn.Sequential(nn.Linear(2 * keypoints, out_dim), nn.ReLU())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) in [0, 1] -> (B, out_dim)."""
        # In C order whatever the caller's strides: on an AVX2 CPU (torch 2.13, oneDNN 3.12)
        # the backward pass over a channels-last batch corrupted the heap and aborted.
        return self.out(self.pool(self.backbone(images.contiguous() * 2.0 - 1.0)))


class ObservationEncoder(nn.Module):
    """Per observation step: low-dim MLP features and each camera's features, concatenated;
    the steps of the horizon flattened into the U-Net's global condition."""

    def __init__(self, obs_dim: int, lowdim_dim: int, cameras: tuple[str, ...],
                 image_channels: tuple[int, ...], keypoints: int, image_dim: int,
                 obs_horizon: int) -> None:
        super().__init__()
        self.cameras = cameras
        self.lowdim = nn.Sequential(nn.Linear(obs_dim, lowdim_dim), nn.Mish(),
                                    nn.Linear(lowdim_dim, lowdim_dim))
        self.images = nn.ModuleDict({cam: ResNetImageEncoder(image_channels, keypoints, image_dim)
                                     for cam in cameras})
        self.out_dim = obs_horizon * (lowdim_dim + len(cameras) * image_dim)

    def forward(self, obs: torch.Tensor, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs (B, To, D); images[cam] (B, To, 3, H, W) -> (B, out_dim)."""
        b, steps = obs.shape[:2]
        parts = [self.lowdim(obs)]
        for cam in self.cameras:
            frames = images[cam]
            parts.append(self.images[cam](frames.flatten(0, 1)).reshape(b, steps, -1))
        return torch.cat(parts, dim=-1).reshape(b, -1)
