"""Our diffusion policy against LeRobot's DiffusionPolicy at the same architecture, both
measured in one run, in the same interpreter and torch build (LeRobot's environment:
``benchmarks/setup-lerobot.sh``).

"The same architecture": the same conditional 1-D U-Net (down_dims, kernel size, GroupNorm
groups, diffusion-step embedding width, FiLM scale and bias), observation horizon,
prediction horizon, 100 training timesteps, squared-cosine betas, epsilon prediction, and
the same sampler and number of steps (DDPM 100 as Chi et al. sample, DDIM 100/10/5/1).
What differs, by each design: LeRobot feeds the low-dim observation straight into the
U-Net's global condition (joint state as ``observation.state``, the rest as
``observation.environment_state``) where ours passes it through a small MLP first; its
image encoder is always torchvision's full-width ResNet-18 with group norm (ours has the
config's stage widths: full width in the paper config). So the parameter counts differ a
little and the table shows both.

Inference: one chunk for one observation history; training: gradient steps per second at
the config's batch size on random windows, AdamW, no EMA on either side. Each
measurement runs in a fresh process; "MiB" is, on a CPU, its peak resident memory less
the process's size once the libraries were imported, on a GPU its peak allocated memory.

Usage (from the repository root, in LeRobot's environment):
    .venv-lerobot/bin/python benchmarks/policy_lerobot.py [--device auto|cpu|cuda]
        [--configs small,paper] [--images] [--out benchmarks/results]
benchmarks/policy.py runs it itself when that environment exists.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]

from policy import (  # noqa: E402  (the path above makes the repository importable)
    ACTION_DIM,
    CAMERAS,
    IMAGE_SIZE,
    OBS_DIM,
    SAMPLERS,
    _in_fresh_process,
    _memory,
    _rss_mib,
    add_common_args,
    measure_inference,
    measure_training,
    repeats_for,
    time_chunks,
    time_steps,
    variants,
)

STATE_DIM = 17  # the joints; the rest of the observation is the environment's state


def _lerobot_policy(config_name: str, images: bool, device: str, sampler: str = "DDPM",
                    steps: int | None = None) -> tuple[Any, Any]:
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from learning.config import CONFIGS

    ours = CONFIGS[config_name]().policy
    features = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
                "observation.environment_state": PolicyFeature(FeatureType.ENV,
                                                               (OBS_DIM - STATE_DIM,))}
    if images:
        for camera in CAMERAS:
            features[f"observation.images.{camera}"] = PolicyFeature(
                FeatureType.VISUAL, (3, *IMAGE_SIZE))
    config = DiffusionConfig(
        n_obs_steps=ours.obs_horizon, horizon=ours.pred_horizon,
        n_action_steps=ours.action_horizon, input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        down_dims=ours.down_dims, kernel_size=ours.kernel_size, n_groups=ours.n_groups,
        diffusion_step_embed_dim=ours.step_embed_dim,
        num_train_timesteps=ours.num_train_timesteps, noise_scheduler_type=sampler,
        num_inference_steps=steps, crop_shape=None, pretrained_backbone_weights=None,
        spatial_softmax_num_keypoints=ours.image_keypoints, device=device)
    torch.manual_seed(0)
    return DiffusionPolicy(config).to(device), ours


def _lerobot_batch(policy_config: Any, images: bool, batch: int, device: str
                   ) -> dict[str, Any]:
    import torch

    gen = torch.Generator().manual_seed(1)
    obs = torch.rand(batch, policy_config.obs_horizon, OBS_DIM, generator=gen) * 2 - 1
    out = {"observation.state": obs[..., :STATE_DIM],
           "observation.environment_state": obs[..., STATE_DIM:]}
    if images:
        # What DiffusionPolicy.forward / predict_action_chunk stack from the camera keys.
        out["observation.images"] = torch.rand(batch, policy_config.obs_horizon, len(CAMERAS),
                                               3, *IMAGE_SIZE, generator=gen)
    return {k: v.to(device) for k, v in out.items()}


def lerobot_inference(config_name: str, images: bool, device: str, sampler: str, steps: int,
                      repeats: int) -> dict[str, Any]:
    import lerobot.policies.diffusion.modeling_diffusion  # noqa: F401  (imports not counted)
    import torch

    before = _rss_mib()
    policy, ours = _lerobot_policy(config_name, images, device, sampler, steps)
    policy.eval()
    batch = _lerobot_batch(ours, images, 1, device)
    model = policy.diffusion
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    latency = time_chunks(lambda: model.generate_actions(batch), repeats, device)
    return {**latency, **_memory(device, before),
            "parameters": sum(p.numel() for p in policy.parameters())}


def lerobot_training(config_name: str, images: bool, device: str, steps: int
                     ) -> dict[str, Any]:
    import lerobot.policies.diffusion.modeling_diffusion  # noqa: F401  (imports not counted)
    import torch

    from learning.config import CONFIGS

    before = _rss_mib()
    policy, ours = _lerobot_policy(config_name, images, device)
    policy.train()
    size = CONFIGS[config_name]().batch_size
    batch = _lerobot_batch(ours, images, size, device)
    batch["action"] = (torch.rand(size, ours.pred_horizon, ACTION_DIM) * 2 - 1).to(device)
    batch["action_is_pad"] = torch.zeros(size, ours.pred_horizon, dtype=torch.bool,
                                         device=device)
    if images:  # forward() wants the cameras under their own keys
        stacked = batch.pop("observation.images")
        for i, camera in enumerate(CAMERAS):
            batch[f"observation.images.{camera}"] = stacked[:, :, i]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return {**time_steps(step, steps, size, device), **_memory(device, before)}


def _mib(row: dict[str, Any]) -> float:
    """A CPU run's added resident memory, a GPU run's peak allocated memory."""
    return row["peak_mib"] if row["memory"] == "GPU allocated" else row["added_mib"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(parser)
    args = parser.parse_args()
    import lerobot
    import torch
    from rich.console import Console
    from rich.table import Table

    from learning.config import resolve_device

    device = resolve_device(args.device)
    console = Console(width=150)
    implementations = (("ours", measure_inference, measure_training),
                       ("LeRobot", lerobot_inference, lerobot_training))
    inference, training = [], []
    for config_name, images in variants(args):
        label = f"{config_name}{' + 2 cameras' if images else ''}"
        for sampler, steps in SAMPLERS:
            repeats = repeats_for(config_name, images, steps)
            for name, infer, _ in implementations:
                console.print(f"inference · {name} · {label} · {sampler} {steps} …",
                              highlight=False)
                row = _in_fresh_process(infer, config_name, images, device, sampler, steps,
                                        repeats)
                inference.append({"implementation": name, "config": config_name,
                                  "images": images, "sampler": sampler, "steps": steps, **row})
        for name, _, train in implementations:
            console.print(f"training · {name} · {label} …", highlight=False)
            row = _in_fresh_process(train, config_name, images, device, args.train_steps)
            training.append({"implementation": name, "config": config_name, "images": images,
                             **row})

    gpu = torch.cuda.get_device_name(device) if device.startswith("cuda") else None
    title = (f"{gpu or device} ({platform.machine()}, {os.cpu_count()} CPUs, torch "
             f"{torch.__version__}, {torch.get_num_threads()} threads, LeRobot "
             f"{lerobot.__version__})")

    def pair(rows: list[dict[str, Any]], r: dict[str, Any], *keys: str) -> dict[str, Any]:
        return next(o for o in rows if o["implementation"] == "ours"
                    and all(o[k] == r[k] for k in ("config", "images", *keys)))

    table = Table(title=f"inference per action chunk, ours vs LeRobot · {title}")
    for col in ("config", "sampler", "steps", "ours ms", "params", "LeRobot ms", "params ",
                "LeRobot / ours", "ours MiB", "LeRobot MiB"):
        table.add_column(col, justify="left" if col in ("config", "sampler") else "right")
    for r in inference:
        if r["implementation"] != "LeRobot":
            continue
        o = pair(inference, r, "sampler", "steps")
        table.add_row(f"{r['config']}{' + cams' if r['images'] else ''}", r["sampler"],
                      str(r["steps"]), f"{o['median_ms']:.1f}",
                      f"{o['parameters'] / 1e6:.1f} M", f"{r['median_ms']:.1f}",
                      f"{r['parameters'] / 1e6:.1f} M",
                      f"{r['median_ms'] / o['median_ms']:.2f}×", f"{_mib(o):.0f}",
                      f"{_mib(r):.0f}")
    console.print(table)
    table = Table(title=f"training, ours vs LeRobot · {title}")
    for col in ("config", "batch", "ours samples/s", "LeRobot samples/s", "ours / LeRobot",
                "ours MiB", "LeRobot MiB"):
        table.add_column(col, justify="left" if col == "config" else "right")
    for r in training:
        if r["implementation"] != "LeRobot":
            continue
        o = pair(training, r)
        table.add_row(f"{r['config']}{' + cams' if r['images'] else ''}", str(r["batch_size"]),
                      f"{o['samples_per_s']:.0f}", f"{r['samples_per_s']:.0f}",
                      f"{o['samples_per_s'] / r['samples_per_s']:.2f}×",
                      f"{_mib(o):.0f}", f"{_mib(r):.0f}")
    console.print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy_lerobot.json").write_text(json.dumps(
        {"meta": {"machine": platform.machine(), "cpus": os.cpu_count(), "device": device,
                  "gpu": gpu, "torch": torch.__version__, "lerobot": lerobot.__version__,
                  "python": platform.python_version(), "obs_dim": OBS_DIM,
                  "state_dim": STATE_DIM, "action_dim": ACTION_DIM},
         "inference": inference, "training": training}, indent=2) + "\n")


if __name__ == "__main__":
    main()
