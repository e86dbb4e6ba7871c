"""Data-parallel training over several GPUs (or CPU processes) with torch.distributed.

``torchrun --nproc-per-node N -m robocopilot.cli train ...`` starts N copies of the same
training; each finds its rank in the environment torchrun sets (RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT). Every rank draws the same global batch indices for a
step and trains on its own slice of them, DDP averages the gradients, so the weights stay
identical on every rank and the global batch is the config's ``batch_size`` whatever the
number of GPUs. Rank 0 alone validates, reports progress, saves the training state and
writes the checkpoint. NCCL on CUDA, gloo on CPU (which is how the tests run it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class Group:
    rank: int
    world: int
    local_rank: int

    @property
    def main(self) -> bool:
        return self.rank == 0


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def join(device: str) -> tuple[Group | None, str]:
    """The process group torchrun set up for this process (None when it runs alone) and
    the device this rank trains on."""
    if world_size() <= 1:
        return None, device
    group = Group(int(os.environ["RANK"]), world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    if device.startswith("cuda"):
        device = f"cuda:{group.local_rank}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return group, device


def leave(group: Group | None) -> None:
    if group is not None and dist.is_initialized():
        dist.barrier()  # rank 0 has written the checkpoint before anyone reports done
        dist.destroy_process_group()


def mean(value: float, group: Group | None, device: str) -> float:
    """The mean of a scalar over the ranks (the logged loss of a step)."""
    if group is None:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / group.world


class LossModule(nn.Module):
    """The model's training loss as a forward pass, which is what DDP wraps: it must see
    the forward call to synchronise the gradients of the backward that follows."""

    def __init__(self, model: Any) -> None:
        super().__init__()
        self.model = model

    def forward(self, *args: Any) -> torch.Tensor:
        loss: torch.Tensor = self.model.loss(*args)
        return loss


def wrap(model: nn.Module, group: Group | None, device: str) -> nn.Module:
    module = LossModule(model)
    if group is None:
        return module
    return nn.parallel.DistributedDataParallel(
        module, device_ids=[device] if device.startswith("cuda") else None)
