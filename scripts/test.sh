#!/usr/bin/env bash
# Sets up and runs the whole test suite: installs the system services the tests start
# themselves where missing (PostgreSQL, Chromium, nginx, docker-compose, hey; Debian packages,
# as root), creates/updates .venv, then lint, types and tests.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
missing=()
# The server tests start a real PostgreSQL (initdb/pg_ctl).
command -v initdb >/dev/null || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 ||
  missing+=(postgresql)
# Browser tests drive Debian's Chromium headless (no browser is downloaded by a test tool).
command -v chromium >/dev/null || missing+=(chromium)
# The stack is served through the documented TLS reverse proxy (docs/nginx.conf).
command -v nginx >/dev/null || [ -x /usr/sbin/nginx ] || missing+=(nginx)
# The compose file is validated with docker-compose (no engine needed for that).
command -v docker-compose >/dev/null || missing+=(docker-compose)
# The fleet benchmark's robots are driven by a compiled load tool (its smoke test runs it).
command -v hey >/dev/null || missing+=(hey)
if [ ${#missing[@]} -gt 0 ]; then
  apt-get update && apt-get install -y "${missing[@]}"
fi
./scripts/setup-env.sh dev
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest -n 2 "$@"
