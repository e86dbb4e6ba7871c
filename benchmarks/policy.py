"""Diffusion policy speed: inference latency per action chunk and training throughput, for
the small and the paper-size configuration, with peak memory.

Inference: one chunk (pred horizon 16 × 20 actions) for one observation history of the
`pick` layout, by DDIM at 1, 5, 10 and 100 steps; the baseline in the same run is DDPM's
full 100-step reverse chain (how Chi et al. sample), which DDIM's step counts are compared
against. Training: gradient steps per second at the configuration's batch size on random
windows of the same layout, times the batch size = samples/s. Each measurement runs in a
fresh process, so its peak resident memory (CPU) or peak allocated memory (GPU) is its own;
"added" is the peak less the process's size before the model was built.

With ``--images`` each config is measured again as a camera policy (``--obs cameras``):
the two wrist cameras at the size the robot delivers (96×128, cropped to 84×112 as in
training) and proprioception, once per image encoder in ``--encoders`` (the small CNN the
simulated tasks train with on a CPU, and the ResNet-18 layout).

The LeRobot baseline: where LeRobot's environment exists (benchmarks/setup-lerobot.sh),
the same run goes on with benchmarks/policy_lerobot.py in it, which measures ours and
LeRobot's DiffusionPolicy at the same architecture side by side in that one torch build.

Usage: python benchmarks/policy.py [--device auto|cpu|cuda] [--configs small,paper]
                                   [--images [--encoders small,resnet18]]
                                   [--lerobot PYTHON | --no-lerobot]
                                   [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

OBS_DIM = 35  # pick: 17 joints + base pose (3) + bar pose (7) + task type (4) + length + bin (3)
CAMERA_OBS_DIM = 20  # a camera policy's low-dim input: 17 joints + base pose (3)
RESNET18_WIDTHS = (64, 128, 256, 512)
ACTION_DIM = 20
SAMPLERS = (("DDPM", 100), ("DDIM", 100), ("DDIM", 10), ("DDIM", 5), ("DDIM", 1))


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def policy_config(config_name: str, encoder: str | None, like_lerobot: bool = False) -> Any:
    """The config's policy, as a camera policy with ``encoder`` unless that is None.
    ``like_lerobot``: the image encoder as LeRobot's (torchvision's ResNet-18 widths, a
    feature of two values per keypoint), for policy_lerobot.py's side by side."""
    from learning.config import CONFIGS, observing

    config = CONFIGS[config_name]()
    if encoder is None:
        return config.policy
    policy = replace(observing(config, "cameras").policy, image_encoder=encoder)
    if like_lerobot:
        policy = replace(policy, image_channels=RESNET18_WIDTHS,
                         image_feature_dim=2 * policy.image_keypoints)
    return policy


def obs_dim(policy: Any) -> int:
    return CAMERA_OBS_DIM if policy.obs == "cameras" else OBS_DIM


def label(config_name: str, encoder: str | None) -> str:
    return config_name if encoder is None else f"{config_name} + cams ({encoder})"


def _model(config_name: str, encoder: str | None, device: str, like_lerobot: bool) -> Any:
    import torch

    from learning.diffusion import DiffusionPolicyModel

    policy = policy_config(config_name, encoder, like_lerobot)
    torch.manual_seed(0)
    return DiffusionPolicyModel(policy, obs_dim(policy), ACTION_DIM).to(device), policy


def _inputs(policy: Any, batch: int, device: str) -> tuple[Any, dict[str, Any]]:
    import torch

    gen = torch.Generator().manual_seed(1)
    obs = torch.rand(batch, policy.obs_horizon, obs_dim(policy), generator=gen) * 2 - 1
    images = {c: torch.rand(batch, policy.obs_horizon, 3, *policy.image_size, generator=gen)
              for c in policy.cameras}
    return obs.to(device), {c: v.to(device) for c, v in images.items()}


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure_inference(config_name: str, encoder: str | None, device: str, sampler: str,
                      steps: int, repeats: int, like_lerobot: bool = False) -> dict[str, Any]:
    import torch

    from learning.schedulers import DDPMScheduler

    before = _rss_mib()
    model, policy = _model(config_name, encoder, device, like_lerobot)
    model.eval()
    obs, imgs = _inputs(policy, 1, device)
    gen = torch.Generator(device=device).manual_seed(0)
    scheduler = DDPMScheduler(policy.num_train_timesteps) if sampler == "DDPM" else None
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    latency = time_chunks(lambda: model.sample(obs, imgs, gen, steps, scheduler), repeats,
                          device)
    return {**latency, **_memory(device, before),
            "parameters": sum(p.numel() for p in model.parameters())}


def time_chunks(sample: Any, repeats: int, device: str) -> dict[str, float]:
    """Median and p90 wall time (ms) of ``sample()`` over ``repeats`` calls after one
    warm-up call (allocator, kernels), without autograd."""
    import torch

    times = []
    with torch.inference_mode():
        sample()
        for _ in range(repeats):
            _sync(device)
            start = time.perf_counter()
            sample()
            _sync(device)
            times.append((time.perf_counter() - start) * 1000.0)
    return {"median_ms": statistics.median(times), "p90_ms": sorted(times)[
        min(len(times) - 1, int(0.9 * len(times)))], "repeats": repeats}


def time_steps(step: Any, steps: int, batch: int, device: str) -> dict[str, float]:
    """Throughput of ``step()`` (one gradient step at ``batch``) over ``steps`` calls
    after one warm-up step (optimizer state allocated, kernels chosen)."""
    step()
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(device)
    seconds = time.perf_counter() - start
    return {"batch_size": batch, "steps": steps, "steps_per_s": steps / seconds,
            "samples_per_s": steps * batch / seconds}


def measure_training(config_name: str, encoder: str | None, device: str, steps: int,
                     like_lerobot: bool = False) -> dict[str, Any]:
    import torch

    from learning.config import CONFIGS

    before = _rss_mib()
    model, policy = _model(config_name, encoder, device, like_lerobot)
    model.train()
    batch = CONFIGS[config_name]().batch_size
    obs, imgs = _inputs(policy, batch, device)
    actions = (torch.rand(batch, policy.pred_horizon, ACTION_DIM) * 2 - 1).to(device)
    weights = torch.ones(batch, device=device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator(device=device).manual_seed(0)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        loss = model.loss(obs, imgs, actions, weights, gen)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return {**time_steps(step, steps, batch, device), **_memory(device, before),
            "parameters": sum(p.numel() for p in model.parameters())}


def _memory(device: str, before: float) -> dict[str, float]:
    import torch

    if device.startswith("cuda"):
        return {"peak_mib": torch.cuda.max_memory_allocated() / 2**20, "added_mib": float("nan"),
                "memory": "GPU allocated"}
    peak = _rss_mib()
    return {"peak_mib": peak, "added_mib": peak - before, "memory": "CPU resident"}


def _in_fresh_process(fn: Any, *args: Any) -> dict[str, Any]:
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, args)


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """The options this benchmark and its LeRobot baseline (policy_lerobot.py) share."""
    parser.add_argument("--device", default="auto")
    parser.add_argument("--configs", default="small,paper")
    parser.add_argument("--images", action="store_true",
                        help="also as camera policies: two wrist cameras, 96×128 cropped "
                             "to 84×112, and proprioception")
    parser.add_argument("--encoders", default="small,resnet18",
                        help="the image encoders measured with --images")
    parser.add_argument("--train-steps", type=int, default=10)
    parser.add_argument("--out", default="benchmarks/results")


def variants(args: argparse.Namespace) -> list[tuple[str, str | None]]:
    """(config name, image encoder or None) to measure: every config on the state, then
    with --images every config as a camera policy with each encoder."""
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    encoders = [e.strip() for e in args.encoders.split(",") if e.strip()]
    from learning.config import IMAGE_ENCODERS

    unknown = sorted(set(encoders) - set(IMAGE_ENCODERS))
    if unknown:
        raise SystemExit(f"--encoders: no encoder {', '.join(unknown)} (one of "
                         f"{', '.join(IMAGE_ENCODERS)})")
    return [(c, None) for c in configs] + [(c, e) for c in configs for e in encoders
                                           if args.images]


def repeats_for(config_name: str, encoder: str | None, steps: int) -> int:
    """Long chains of the big network on a CPU: fewer repeats, same median."""
    return 3 if steps >= 100 and (config_name == "paper" or encoder is not None) else 10


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(parser)
    parser.add_argument("--lerobot", default=".venv-lerobot/bin/python", metavar="PYTHON",
                        help="the interpreter of LeRobot's environment (benchmarks/"
                             "setup-lerobot.sh); the baseline runs where it exists")
    parser.add_argument("--no-lerobot", action="store_true", help="skip the LeRobot baseline")
    args = parser.parse_args()
    import torch

    from learning.config import resolve_device

    device = resolve_device(args.device)
    console = Console(width=150)
    inference, training = [], []
    for config_name, encoder in variants(args):
        name = label(config_name, encoder)
        for sampler, steps in SAMPLERS:
            repeats = repeats_for(config_name, encoder, steps)
            console.print(f"inference · {name} · {sampler} {steps} steps …", highlight=False)
            row = _in_fresh_process(measure_inference, config_name, encoder, device, sampler,
                                    steps, repeats)
            inference.append({"config": config_name, "encoder": encoder, "sampler": sampler,
                              "steps": steps, **row})
        console.print(f"training · {name} …", highlight=False)
        row = _in_fresh_process(measure_training, config_name, encoder, device,
                                args.train_steps)
        training.append({"config": config_name, "encoder": encoder, **row})

    gpu = torch.cuda.get_device_name(device) if device.startswith("cuda") else None
    title = (f"diffusion policy on {gpu or device} ({platform.machine()}, {os.cpu_count()} "
             f"CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads)")
    table = Table(title=f"inference per action chunk · {title}")
    for col in ("config", "params", "sampler", "steps", "median ms", "p90 ms",
                "vs DDPM 100", "chunks/s", "peak MiB", "added MiB"):
        table.add_column(col, justify="left" if col in ("config", "sampler") else "right")
    for r in inference:
        base = next(b for b in inference if b["config"] == r["config"]
                    and b["encoder"] == r["encoder"] and b["sampler"] == "DDPM")
        table.add_row(label(r["config"], r["encoder"]),
                      f"{r['parameters'] / 1e6:.1f} M", r["sampler"], str(r["steps"]),
                      f"{r['median_ms']:.1f}", f"{r['p90_ms']:.1f}",
                      f"{base['median_ms'] / r['median_ms']:.1f}×",
                      f"{1000.0 / r['median_ms']:.1f}", f"{r['peak_mib']:.0f}",
                      f"{r['added_mib']:.0f}")
    console.print(table)
    table = Table(title=f"training · {title}")
    for col in ("config", "params", "batch", "steps/s", "samples/s", "peak MiB", "added MiB"):
        table.add_column(col, justify="left" if col == "config" else "right")
    for r in training:
        table.add_row(label(r["config"], r["encoder"]), f"{r['parameters'] / 1e6:.2f} M",
                      str(r["batch_size"]),
                      f"{r['steps_per_s']:.2f}", f"{r['samples_per_s']:.0f}",
                      f"{r['peak_mib']:.0f}", f"{r['added_mib']:.0f}")
    console.print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.json").write_text(json.dumps(
        {"meta": {"machine": platform.machine(), "cpus": os.cpu_count(), "device": device,
                  "gpu": gpu,
                  "torch": torch.__version__, "python": platform.python_version(),
                  "obs_dim": OBS_DIM, "camera_obs_dim": CAMERA_OBS_DIM,
                  "action_dim": ACTION_DIM},
         "inference": inference, "training": training}, indent=2) + "\n")
    if args.no_lerobot:
        return
    if not Path(args.lerobot).exists():
        console.print(f"LeRobot baseline skipped: no {args.lerobot} (benchmarks/"
                      "setup-lerobot.sh makes it)", highlight=False)
        return
    baseline = [args.lerobot, str(Path(__file__).with_name("policy_lerobot.py")), "--device",
                args.device, "--configs", args.configs, "--train-steps",
                str(args.train_steps), "--encoders", args.encoders, "--out", args.out] + (
                    ["--images"] if args.images else [])
    sys.exit(subprocess.run(baseline).returncode)


if __name__ == "__main__":
    main()
