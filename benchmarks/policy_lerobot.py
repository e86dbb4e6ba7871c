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
image encoder is always torchvision's ResNet-18. For the camera rows ours is therefore
built as LeRobot's: the ResNet-18 layout at torchvision's widths (64 ... 512) with group
norm, 32 spatial-softmax keypoints, a feature of two values per keypoint, one encoder per
camera, the 96×128 frames cropped to 84×112 (at random in training); only the encoder
"resnet18" of ``--encoders`` has a LeRobot counterpart. So the parameter counts differ a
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
    OBS_DIM,
    SAMPLERS,
    _in_fresh_process,
    _memory,
    _rss_mib,
    add_common_args,
    label,
    measure_inference,
    measure_training,
    obs_dim,
    policy_config,
    repeats_for,
    time_chunks,
    time_steps,
    variants,
)

STATE_DIM = 17  # the joints; the rest of the observation is the environment's state


def _lerobot_policy(config_name: str, encoder: str | None, device: str, sampler: str = "DDPM",
                    steps: int | None = None) -> tuple[Any, Any]:
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    ours = policy_config(config_name, encoder, like_lerobot=True)
    if encoder is None:
        features = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
                    "observation.environment_state": PolicyFeature(
                        FeatureType.ENV, (OBS_DIM - STATE_DIM,))}
    else:  # proprioception (the joints and the base pose) and the cameras
        features = {"observation.state": PolicyFeature(FeatureType.STATE, (obs_dim(ours),))}
        for camera in ours.cameras:
            features[f"observation.images.{camera}"] = PolicyFeature(
                FeatureType.VISUAL, (3, *ours.image_size))
    config = DiffusionConfig(
        n_obs_steps=ours.obs_horizon, horizon=ours.pred_horizon,
        n_action_steps=ours.action_horizon, input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        down_dims=ours.down_dims, kernel_size=ours.kernel_size, n_groups=ours.n_groups,
        diffusion_step_embed_dim=ours.step_embed_dim,
        num_train_timesteps=ours.num_train_timesteps, noise_scheduler_type=sampler,
        num_inference_steps=steps, crop_shape=ours.image_crop, crop_is_random=True,
        vision_backbone="resnet18", pretrained_backbone_weights=None, use_group_norm=True,
        use_separate_rgb_encoder_per_camera=True,
        spatial_softmax_num_keypoints=ours.image_keypoints, device=device)
    torch.manual_seed(0)
    return DiffusionPolicy(config).to(device), ours


def _lerobot_batch(ours: Any, batch: int, device: str) -> dict[str, Any]:
    import torch

    gen = torch.Generator().manual_seed(1)
    obs = torch.rand(batch, ours.obs_horizon, obs_dim(ours), generator=gen) * 2 - 1
    if not ours.cameras:
        out = {"observation.state": obs[..., :STATE_DIM],
               "observation.environment_state": obs[..., STATE_DIM:]}
    else:
        # What DiffusionPolicy.forward / predict_action_chunk stack from the camera keys.
        out = {"observation.state": obs,
               "observation.images": torch.rand(batch, ours.obs_horizon, len(ours.cameras), 3,
                                                *ours.image_size, generator=gen)}
    return {k: v.to(device) for k, v in out.items()}


def lerobot_inference(config_name: str, encoder: str | None, device: str, sampler: str,
                      steps: int, repeats: int, like_lerobot: bool = True) -> dict[str, Any]:
    import lerobot.policies.diffusion.modeling_diffusion  # noqa: F401  (imports not counted)
    import torch

    before = _rss_mib()
    policy, ours = _lerobot_policy(config_name, encoder, device, sampler, steps)
    policy.eval()
    batch = _lerobot_batch(ours, 1, device)
    model = policy.diffusion
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    latency = time_chunks(lambda: model.generate_actions(batch), repeats, device)
    return {**latency, **_memory(device, before),
            "parameters": sum(p.numel() for p in policy.parameters())}


def lerobot_training(config_name: str, encoder: str | None, device: str, steps: int,
                     like_lerobot: bool = True) -> dict[str, Any]:
    import lerobot.policies.diffusion.modeling_diffusion  # noqa: F401  (imports not counted)
    import torch

    from learning.config import CONFIGS

    before = _rss_mib()
    policy, ours = _lerobot_policy(config_name, encoder, device)
    policy.train()
    size = CONFIGS[config_name]().batch_size
    batch = _lerobot_batch(ours, size, device)
    batch["action"] = (torch.rand(size, ours.pred_horizon, ACTION_DIM) * 2 - 1).to(device)
    batch["action_is_pad"] = torch.zeros(size, ours.pred_horizon, dtype=torch.bool,
                                         device=device)
    if ours.cameras:  # forward() wants the cameras under their own keys
        stacked = batch.pop("observation.images")
        for i, camera in enumerate(ours.cameras):
            batch[f"observation.images.{camera}"] = stacked[:, :, i]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return {**time_steps(step, steps, size, device), **_memory(device, before),
            "parameters": sum(p.numel() for p in policy.parameters())}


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
    # LeRobot's image encoder is a ResNet-18: the small CNN has no counterpart there.
    for config_name, encoder in [(c, e) for c, e in variants(args) if e in (None, "resnet18")]:
        shown = label(config_name, encoder)
        for sampler, steps in SAMPLERS:
            repeats = repeats_for(config_name, encoder, steps)
            for name, infer, _ in implementations:
                console.print(f"inference · {name} · {shown} · {sampler} {steps} …",
                              highlight=False)
                row = _in_fresh_process(infer, config_name, encoder, device, sampler, steps,
                                        repeats, True)
                inference.append({"implementation": name, "config": config_name,
                                  "encoder": encoder, "sampler": sampler, "steps": steps,
                                  **row})
        for name, _, train in implementations:
            console.print(f"training · {name} · {shown} …", highlight=False)
            row = _in_fresh_process(train, config_name, encoder, device, args.train_steps,
                                    True)
            training.append({"implementation": name, "config": config_name,
                             "encoder": encoder, **row})

    gpu = torch.cuda.get_device_name(device) if device.startswith("cuda") else None
    title = (f"{gpu or device} ({platform.machine()}, {os.cpu_count()} CPUs, torch "
             f"{torch.__version__}, {torch.get_num_threads()} threads, LeRobot "
             f"{lerobot.__version__})")

    def pair(rows: list[dict[str, Any]], r: dict[str, Any], *keys: str) -> dict[str, Any]:
        return next(o for o in rows if o["implementation"] == "ours"
                    and all(o[k] == r[k] for k in ("config", "encoder", *keys)))

    table = Table(title=f"inference per action chunk, ours vs LeRobot · {title}")
    for col in ("config", "sampler", "steps", "ours ms", "params", "LeRobot ms", "params ",
                "LeRobot / ours", "ours MiB", "LeRobot MiB"):
        table.add_column(col, justify="left" if col in ("config", "sampler") else "right")
    for r in inference:
        if r["implementation"] != "LeRobot":
            continue
        o = pair(inference, r, "sampler", "steps")
        table.add_row(label(r["config"], r["encoder"]), r["sampler"],
                      str(r["steps"]), f"{o['median_ms']:.1f}",
                      f"{o['parameters'] / 1e6:.1f} M", f"{r['median_ms']:.1f}",
                      f"{r['parameters'] / 1e6:.1f} M",
                      f"{r['median_ms'] / o['median_ms']:.2f}×", f"{_mib(o):.0f}",
                      f"{_mib(r):.0f}")
    console.print(table)
    table = Table(title=f"training, ours vs LeRobot · {title}")
    for col in ("config", "batch", "ours params", "LeRobot params", "ours samples/s",
                "LeRobot samples/s", "ours / LeRobot", "ours MiB", "LeRobot MiB"):
        table.add_column(col, justify="left" if col == "config" else "right")
    for r in training:
        if r["implementation"] != "LeRobot":
            continue
        o = pair(training, r)
        table.add_row(label(r["config"], r["encoder"]), str(r["batch_size"]),
                      f"{o['parameters'] / 1e6:.2f} M", f"{r['parameters'] / 1e6:.2f} M",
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
