#!/usr/bin/env bash
# The GPU figures in one command, on a machine with an NVIDIA GPU:
#   1. the policy benchmark on CUDA, both configs, with and without the two wrist cameras,
#      and beside it LeRobot's DiffusionPolicy at the same architecture (LEROBOT=0 skips
#      making LeRobot's environment, benchmarks/setup-lerobot.sh);
#   2. a paper-size training run on 10 recorded `pick` demonstrations (timed), and the
#      same run data-parallel over every GPU when there are several (torchrun).
# Everything lands in benchmarks/results/gpu/, each file with the card's name.
# The project's own setup pins torch's CPU build, so this uses an environment of its own
# (.venv-gpu) with the CUDA build from the package index.
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${STEPS:-5000}"  # paper-size training steps (the paper trains far longer)
if [ ! -x .venv-gpu/bin/python ]; then
  python3 -m venv .venv-gpu
fi
py=.venv-gpu/bin/python
$py -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null ||
  $py -m pip install -q "torch>=2.13"
$py -m pip install -q -e .
gpu=$($py -c "import torch, sys
if not torch.cuda.is_available():
    sys.exit('no CUDA device is visible to torch')
print(torch.cuda.get_device_name(0))")
echo "GPU: $gpu"
out=benchmarks/results/gpu
mkdir -p "$out"
if [ "${LEROBOT:-1}" = 1 ] && [ ! -x .venv-lerobot/bin/python ]; then
  benchmarks/setup-lerobot.sh
fi
$py benchmarks/policy.py --device cuda --images --out "$out"
demos=runs/gpu-demos
if [ ! -d "$demos" ] || [ -z "$(ls -A "$demos")" ]; then
  $py -m robocopilot.cli control --task pick --policy none --episodes 10 --out "$demos" \
    --json > "$out/demos.json"
fi
annotate() {  # annotate FILE WALL_SECONDS LABEL: the card, the wall time, steps per second
  $py - "$1" "$gpu" "$2" "$3" <<'PY'
import json, sys
path, gpu, wall, label = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
result = json.loads(open(path).read())
result.update(gpu=gpu, wall_seconds=wall,
              steps_per_second=result["steps"] / max(result["seconds"], 1e-9))
open(path, "w").write(json.dumps(result, indent=1) + "\n")
print(f"{label}, {result['steps']} steps on {gpu}: {result['seconds']:.0f} s "
      f"({result['steps_per_second']:.1f} steps/s), final loss {result['train_loss']:.4f}")
PY
}
start=$(date +%s)
$py -m robocopilot.cli train --episodes "$demos" --config paper --device cuda \
  --steps "$steps" --out runs/gpu-paper.pt | tail -1 > "$out/train-paper.json"
annotate "$out/train-paper.json" "$(($(date +%s) - start))" "paper config, 1 GPU"
# Several GPUs: the same training data-parallel over all of them (the same global batch).
gpus=$($py -c "import torch; print(torch.cuda.device_count())")
if [ "$gpus" -gt 1 ]; then
  start=$(date +%s)
  .venv-gpu/bin/torchrun --standalone --nproc-per-node "$gpus" -m robocopilot.cli train \
    --episodes "$demos" --config paper --device cuda --steps "$steps" \
    --out runs/gpu-paper-ddp.pt | grep '^{' | tail -1 > "$out/train-paper-ddp.json"
  annotate "$out/train-paper-ddp.json" "$(($(date +%s) - start))" "paper config, $gpus GPUs"
fi
