#!/usr/bin/env bash
# Creates .venv (once) and installs the project into it with an extra: by default "all"
# (every role: server, control, worker), "dev" for the tests, or one role alone.
# Idempotent: a second run only checks that everything is there.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-all}"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
# torch: the CPU build these machines keep on disk. Installed first and pinned, because a
# bare range would pull a multi-GB CUDA build; any installed torch is left alone.
.venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".${extras:+[$extras]}"
