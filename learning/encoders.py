"""Observation encoders written in torch (no downloaded weights): an MLP over the low-dim
state, and per camera a CNN with GroupNorm (BatchNorm misbehaves with the small batches and
EMA of diffusion policy) and spatial-softmax keypoints: the paper's ResNet-18 layout, or a
small four-layer net that trains on a CPU. Frames are cropped as Chi et al. do: at random
in training, at the centre when acting."""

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


class KeypointImageEncoder(nn.Module):
    """A convolutional backbone (the subclass's), spatial-softmax keypoints, a linear head."""

    def __init__(self, backbone: nn.Sequential, backbone_channels: int, keypoints: int,
                 out_dim: int) -> None:
        super().__init__()
        self.backbone = backbone
        self.pool = SpatialSoftmax(backbone_channels, keypoints)
        self.out = nn.Sequential(nn.Linear(2 * keypoints, out_dim), nn.ReLU())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) in [0, 1] -> (B, out_dim)."""
        # In C order whatever the caller's strides: on an AVX2 CPU (torch 2.13, oneDNN 3.12)
        # the backward pass over a channels-last batch corrupted the heap and aborted.
        return self.out(self.pool(self.backbone(images.contiguous() * 2.0 - 1.0)))


class ResNetImageEncoder(KeypointImageEncoder):
    """ResNet-18 layout (stem, four stages of two basic blocks) at configurable widths."""

    def __init__(self, channels: tuple[int, ...], keypoints: int, out_dim: int) -> None:
        c0 = channels[0]
        layers: list[nn.Module] = [nn.Conv2d(3, c0, 7, 2, 3, bias=False), _group_norm(c0),
                                   nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
        prev = c0
        for k, ch in enumerate(channels):
            stride = 1 if k == 0 else 2
            layers += [BasicBlock(prev, ch, stride), BasicBlock(ch, ch, 1)]
            prev = ch
        super().__init__(nn.Sequential(*layers), prev, keypoints, out_dim)


class SmallImageEncoder(KeypointImageEncoder):
    """Four 3x3 convolutions (the first three of stride 2) at ``channels``' widths, for
    CPUs. Counted with torch's FlopCounterMode on one 84x112 frame, 32 keypoints: 18.6 M
    multiply-adds and 0.11 M parameters at (16, 32, 64, 128), where the ResNet layout takes
    27.8 M and 0.71 M at the same widths and 379 M and 11.2 M at the paper's (64 ... 512)."""

    def __init__(self, channels: tuple[int, ...], keypoints: int, out_dim: int) -> None:
        layers: list[nn.Module] = []
        prev = 3
        for k, ch in enumerate(channels):
            layers += [nn.Conv2d(prev, ch, 3, 2 if k < len(channels) - 1 else 1, 1,
                                 bias=False), _group_norm(ch), nn.ReLU()]
            prev = ch
        super().__init__(nn.Sequential(*layers), prev, keypoints, out_dim)


IMAGE_ENCODERS = {"resnet18": ResNetImageEncoder, "small": SmallImageEncoder}


def crop(frames: torch.Tensor, size: tuple[int, int], at_random: bool,
         generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, 3, H, W) frames cut to ``size``: each at its own random place (training), or all
    at the centre (acting)."""
    n, _, h, w = frames.shape
    ch, cw = size
    if (ch, cw) == (h, w):
        return frames
    if not at_random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return frames[:, :, top:top + ch, left:left + cw]
    tops = torch.randint(0, h - ch + 1, (n,), generator=generator, device=frames.device)
    lefts = torch.randint(0, w - cw + 1, (n,), generator=generator, device=frames.device)
    rows = tops[:, None] + torch.arange(ch, device=frames.device)  # (N, ch)
    cols = lefts[:, None] + torch.arange(cw, device=frames.device)  # (N, cw)
    index = torch.arange(n, device=frames.device)[:, None, None]
    # (N, ch, cw, 3) by advanced indexing, back to channels first.
    return frames.permute(0, 2, 3, 1)[index, rows[:, :, None], cols[:, None, :]].permute(
        0, 3, 1, 2)


class ObservationEncoder(nn.Module):
    """Per observation step: low-dim MLP features and each camera's features, concatenated;
    the steps of the horizon flattened into the U-Net's global condition."""

    def __init__(self, obs_dim: int, lowdim_dim: int, cameras: tuple[str, ...],
                 image_channels: tuple[int, ...], keypoints: int, image_dim: int,
                 obs_horizon: int, image_encoder: str = "resnet18",
                 image_crop: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.cameras = cameras
        self.image_crop = image_crop
        self.lowdim = nn.Sequential(nn.Linear(obs_dim, lowdim_dim), nn.Mish(),
                                    nn.Linear(lowdim_dim, lowdim_dim))
        encoder = IMAGE_ENCODERS[image_encoder]
        self.images = nn.ModuleDict({cam: encoder(image_channels, keypoints, image_dim)
                                     for cam in cameras})
        self.out_dim = obs_horizon * (lowdim_dim + len(cameras) * image_dim)

    def forward(self, obs: torch.Tensor, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs (B, To, D); images[cam] (B, To, 3, H, W) -> (B, out_dim)."""
        b, steps = obs.shape[:2]
        parts = [self.lowdim(obs)]
        for cam in self.cameras:
            frames = images[cam].flatten(0, 1)
            if self.image_crop is not None:
                frames = crop(frames, self.image_crop, at_random=self.training)
            parts.append(self.images[cam](frames).reshape(b, steps, -1))
        return torch.cat(parts, dim=-1).reshape(b, -1)
