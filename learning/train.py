"""Training a diffusion policy on episode directories: from scratch or fine-tuning a
checkpoint, seeded, resumable.

Reproducibility: the weights start from ``seed``; each step's batch indices and its noise
come from generators seeded by (seed, step) alone, so a run resumed from a saved training
state draws exactly what the uninterrupted run would have, and on CPU the loss curve is
bit-identical. The training state (raw and EMA weights, optimizer, learning-rate schedule,
loss curve) is saved beside the output every ``checkpoint_every`` steps as
``<out>.state``, and removed when the checkpoint is written.

Started by torchrun, the same call trains data-parallel on several GPUs
(`learning.distributed`): each rank takes its slice of the step's global batch.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learning import distributed
from learning.checkpoint import (
    Checkpoint,
    CheckpointError,
    RobotLayout,
    atomic_torch_save,
    load_checkpoint,
    save_checkpoint,
)
from learning.config import TrainConfig, resolve_device, small_config
from learning.dataset import (
    DatasetError,
    WindowDataset,
    fit_normalizer,
    load_episodes,
    split_episodes,
)
from learning.diffusion import EMA, DiffusionPolicyModel

VAL_WINDOWS = 256  # validation windows per evaluation: a fixed, evenly spaced subset
VAL_BATCH = 128


@dataclass(frozen=True)
class Progress:
    step: int  # steps done
    total: int
    loss: float
    val_loss: float | None  # set on the steps that computed one


ProgressCallback = Callable[[Progress], None]


@dataclass
class TrainResult:
    checkpoint: Path
    losses: list[float]
    val_losses: list[tuple[int, float]]
    episode_ids: list[str]
    val_episode_ids: list[str]
    seconds: float
    resumed_from: int  # step the run resumed at (0: fresh)

    def metrics(self) -> dict[str, Any]:
        tail = self.losses[-min(50, len(self.losses)):]
        return {"steps": len(self.losses), "train_loss": float(np.mean(tail)),
                "val_loss": self.val_losses[-1][1] if self.val_losses else None,
                "episodes": len(self.episode_ids) + len(self.val_episode_ids),
                "seconds": self.seconds}


def snapshot_path(out: Path, step: int) -> Path:
    return Path(out).with_name(f"{Path(out).stem}-step{step}{Path(out).suffix}")


def state_path(out: Path) -> Path:
    return Path(out).with_name(Path(out).name + ".state")


def _step_generators(seed: int, step: int, device: str, rank: int = 0
                     ) -> tuple[np.random.Generator, torch.Generator]:
    """The step's batch indices come from ``rng`` (the same on every rank); its noise from
    ``gen``, which differs by rank so that the ranks' slices get independent noise."""
    rng = np.random.default_rng([seed, step])
    gen = torch.Generator(device=device)
    noise_seed = int(rng.integers(2**62))
    gen.manual_seed(noise_seed if rank == 0 else
                    int(np.random.default_rng([noise_seed, rank]).integers(2**62)))
    return rng, gen


def _lr_lambda(config: TrainConfig) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return factor


@torch.no_grad()
def validation_loss(model: DiffusionPolicyModel, data: WindowDataset, seed: int,
                    device: str, batch_size: int) -> float:
    indices = np.linspace(0, len(data) - 1, min(VAL_WINDOWS, len(data))).astype(int)
    gen = torch.Generator(device=device)
    gen.manual_seed(seed)
    total, count = 0.0, 0
    for start in range(0, len(indices), batch_size):
        b = data.batch(indices[start:start + batch_size]).to(device)
        total += float(model.loss(b.obs, b.images, b.action, torch.ones_like(b.weight), gen,
                                  b.action_mask)) * len(
            b.weight)
        count += len(b.weight)
    return total / count


def _fingerprint(config: TrainConfig, seed: int, episode_ids: Sequence[str],
                 init: Path | None) -> dict[str, Any]:
    """What a saved training state must match to be resumed."""
    return {"config": config.to_dict(), "seed": seed, "episode_ids": list(episode_ids),
            "init": None if init is None else str(Path(init).resolve())}


def train(episode_dirs: Iterable[Path], config: TrainConfig | None = None,
          out: Path = Path("policy.pt"), init_checkpoint: Path | None = None, seed: int = 0,
          progress_callback: ProgressCallback | None = None, progress_bar: bool = False,
          snapshots: Sequence[int] = ()) -> TrainResult:
    """Train and write the checkpoint to ``out``. With ``init_checkpoint``: fine-tune it,
    keeping its architecture and normaliser (the network's input/output contract). An
    exception from ``progress_callback`` stops training (the last saved state remains).
    ``snapshots``: steps at which the EMA weights so far are also written as a checkpoint,
    `snapshot_path(out, step)` (a success-against-steps curve from one run)."""
    config = config or small_config()
    base = None
    if init_checkpoint is not None:
        base = load_checkpoint(init_checkpoint)
        config = replace(config, policy=base.policy_config)
    policy = config.policy
    group, device = distributed.join(resolve_device(config.device))
    main = group is None or group.main
    if group is not None and config.batch_size % group.world:
        raise ValueError(f"batch size {config.batch_size} does not split over {group.world} "
                         "ranks")
    episodes, layout = load_episodes(episode_dirs, policy.cameras, policy.image_size,
                                     policy.obs, policy.hand_features)
    if base is not None and layout != base.layout:
        raise DatasetError(f"episodes have layout {layout}, the checkpoint {base.layout}")
    robot = RobotLayout.follower()
    if layout.action_size != len(robot.action_names):
        raise DatasetError(f"episodes have {layout.action_size} action values, the robot "
                           f"{len(robot.action_names)}")
    train_eps, val_eps = split_episodes(episodes, config.val_fraction, seed)
    normalizer = base.normalizer if base is not None else fit_normalizer(train_eps)
    data = WindowDataset(train_eps, normalizer, policy.obs_horizon, policy.pred_horizon,
                         config.intervention_weight, config.policy_step_weight,
                         config.blend_rule, config.recovery_weight)
    val_data = (WindowDataset(val_eps, normalizer, policy.obs_horizon, policy.pred_horizon,
                              blend_rule=config.blend_rule)
                if val_eps else None)

    torch.manual_seed(seed)
    model = DiffusionPolicyModel(policy, layout.obs_dim, layout.action_size).to(device)
    if base is not None:
        model.load_state_dict(base.state_dict)
    ema = EMA(model, config.ema_max_decay)
    trainable = distributed.wrap(model, group, device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(config))
    ids = [e.episode_id for e in train_eps]
    val_ids = [e.episode_id for e in val_eps]
    fingerprint = _fingerprint(config, seed, ids + val_ids, init_checkpoint)
    losses: list[float] = []
    val_losses: list[tuple[int, float]] = []
    elapsed = 0.0

    saved_state = state_path(out)
    start_step = 0
    if saved_state.exists():
        try:
            state = torch.load(saved_state, map_location=device, weights_only=True)
        except Exception as e:
            raise CheckpointError(f"{saved_state}: unreadable training state ({e}); delete "
                                  "it to start over") from e
        if state.get("fingerprint") == fingerprint:
            model.load_state_dict(state["model"])
            ema.model.load_state_dict(state["ema"])
            ema.updates = int(state["ema_updates"])
            optimizer.load_state_dict(state["optimizer"])
            schedule.load_state_dict(state["schedule"])
            losses = list(state["losses"])
            val_losses = [(int(s), float(v)) for s, v in state["val_losses"]]
            elapsed = float(state["seconds"])
            start_step = len(losses)

    def save_snapshot(step: int) -> None:
        training = {"episode_ids": ids, "val_episode_ids": val_ids, "seed": seed,
                    "steps": step, "of_steps": config.steps, "losses": list(losses),
                    "seconds": elapsed + time.perf_counter() - started}
        save_checkpoint(Checkpoint(policy, config, ema.model.state_dict(), normalizer, layout,
                                   robot, training), snapshot_path(out, step))

    def save_state() -> None:
        if not main:
            return
        atomic_torch_save({"fingerprint": fingerprint, "model": model.state_dict(),
                           "ema": ema.model.state_dict(), "ema_updates": ema.updates,
                           "optimizer": optimizer.state_dict(), "schedule": schedule.state_dict(),
                           "losses": losses, "val_losses": [list(v) for v in val_losses],
                           "seconds": elapsed + time.perf_counter() - started}, saved_state)

    started = time.perf_counter()
    bar = _progress_bar(config.steps, start_step) if progress_bar and main else None
    rank, world = (group.rank, group.world) if group is not None else (0, 1)
    try:
        model.train()
        for step in range(start_step, config.steps):
            rng, gen = _step_generators(seed, step, device, rank)
            indices = rng.integers(0, len(data), config.batch_size)[rank::world]
            batch = data.batch(indices).to(device)
            loss = trainable(batch.obs, batch.images, batch.action, batch.weight, gen,
                             batch.action_mask)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            ema.update(model)
            losses.append(distributed.mean(loss.item(), group, device))
            done = step + 1
            val = None
            if not main:
                continue
            if val_data is not None and (done % config.val_every == 0 or done == config.steps):
                val = validation_loss(ema.model, val_data, seed, device, VAL_BATCH)
                val_losses.append((done, val))
            if bar is not None:
                bar[0].update(bar[1], completed=done, description=f"loss {losses[-1]:.4f}")
            if progress_callback is not None:
                progress_callback(Progress(done, config.steps, losses[-1], val))
            if done in snapshots:
                save_snapshot(done)
            if done % config.checkpoint_every == 0 and done < config.steps:
                save_state()
    finally:
        if bar is not None:
            bar[0].stop()
    seconds = elapsed + time.perf_counter() - started
    training = {"episode_ids": ids, "val_episode_ids": val_ids, "seed": seed,
                "steps": config.steps, "losses": losses,
                "val_losses": [list(v) for v in val_losses],
                "seconds": seconds, "device": device, "resumed_from": start_step,
                # The parent's own record, without its curves (lineage stays small).
                "init_checkpoint": None if base is None else {
                    k: v for k, v in base.training.items()
                    if k not in ("losses", "val_losses", "init_checkpoint")},
                "finished_at": datetime.now(UTC).isoformat()}
    if group is not None:
        training["distributed"] = {"world_size": group.world, "global_batch":
                                   config.batch_size}
    if main:
        checkpoint = Checkpoint(policy, config, ema.model.state_dict(), normalizer, layout,
                                robot, training)
        save_checkpoint(checkpoint, out)
        saved_state.unlink(missing_ok=True)
    distributed.leave(group)
    return TrainResult(Path(out), losses, val_losses, ids, val_ids, seconds, start_step)


def _progress_bar(total: int, completed: int) -> tuple[Any, Any]:
    from rich import progress
    from rich.console import Console

    # On stderr: stdout carries the commands' results (JSON with --json).
    bar = progress.Progress(progress.TextColumn("{task.description}"), progress.BarColumn(),
                            progress.MofNCompleteColumn(), progress.TimeRemainingColumn(),
                            console=Console(stderr=True))
    task = bar.add_task("training", total=total, completed=completed)
    bar.start()
    return bar, task
