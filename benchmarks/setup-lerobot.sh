#!/usr/bin/env bash
# LeRobot's DiffusionPolicy in an environment of its own, for the side-by-side baseline of
# benchmarks/policy.py (which runs benchmarks/policy_lerobot.py in it when it exists).
#
# Why apart from .venv: LeRobot's vision encoder needs torchvision, and torchvision does not
# import beside the CPU torch build the project installs. Here: torch 2.14.1 with its
# torchvision 0.29.1 (a CUDA build, about 5.5 GB), LeRobot 0.4.4 installed without its
# version pins (it declares torch < 2.11; the modules used here, the diffusion policy and
# its config, run on 2.14), and the packages those modules import.
#
# Usage: benchmarks/setup-lerobot.sh [VENV]   (default .venv-lerobot, git-ignored)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${1:-.venv-lerobot}
python3 -m venv "$venv"
"$venv/bin/pip" install -q torch==2.14.1 torchvision==0.29.1
"$venv/bin/pip" install -q --no-deps lerobot==0.4.4
"$venv/bin/pip" install -q "diffusers>=0.27.2,<0.36" "einops>=0.8,<0.9" draccus==0.10.0 \
    "huggingface-hub>=0.34.2,<0.36" "packaging>=24.2,<26" "datasets>=4,<5" "accelerate>=1.10,<2" \
    "imageio>=2.34,<3" "av>=15,<16" pyserial termcolor deepdiff safetensors numpy rich
"$venv/bin/python" -c "from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy"
echo "LeRobot environment ready: $venv"
