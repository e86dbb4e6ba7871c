#!/usr/bin/env bash
# Builds the stack's images with podman where no image registry is reachable: a base from
# Debian's packages (debootstrap, then podman import), a wheelhouse made on this host (its
# own package index), then the project's Dockerfile for each role on that base, with no
# index at build time, and PostgreSQL from Debian's packages. Each step is skipped when
# its result is there already. As root (debootstrap, podman).
#   scripts/images.sh [WORK]   WORK: where the root file system and the wheelhouse are
#                              made (default: .images/ in the checkout, ignored by git)
# Then `podman-compose up` (or docker-compose against podman's API socket) with
# ROBOCOPILOT_POSTGRES_IMAGE=robocopilot-postgres:latest runs docker-compose.yml.
set -euo pipefail
cd "$(dirname "$0")/.."
work="$(realpath -m "${1:-.images}")"
mkdir -p "$work"
say() { echo "[images] $*" >&2; }
# Containers that ask for no file limits of their own (scripts/images/containers.conf).
export CONTAINERS_CONF="${CONTAINERS_CONF:-$PWD/scripts/images/containers.conf}"

# Python and the run-time libraries of every role (and PostgreSQL for the database's
# image), so that no build step needs a package index. Debian 12's Python is 3.11, the
# project's.
# (libgomp1: Pinocchio's OpenMP runtime.)
packages=python3,python3-venv,python3-pip,ca-certificates,libegl1,libgl1,libegl-mesa0
packages+=,libgl1-mesa-dri,libglib2.0-0,libgomp1,postgresql
# Tagged by its package list: another list is another base.
base="robocopilot-base:bookworm-$(echo "$packages" | sha256sum | cut -c1-12)"
if ! podman image exists "$base"; then
  if [ "$(cat "$work/rootfs.packages" 2>/dev/null)" != "$packages" ]; then
    say "debootstrap: Debian 12 with $packages"
    rm -rf "$work/rootfs" "$work/rootfs.packages"
    debootstrap --variant=minbase --include="$packages" bookworm "$work/rootfs" \
      ${DEBIAN_MIRROR:-} >"$work/debootstrap.log"
    echo "$packages" > "$work/rootfs.packages"
  fi
  say "importing the base image $base"
  tar -C "$work/rootfs" -c . | podman import --change 'CMD ["/bin/bash"]' - "$base" >/dev/null
fi

# The wheelhouse: torch's CPU build and every role's dependencies, as wheels, from this
# host's own pip (its index and the wheels it keeps); setuptools for the project's build.
# Made again (the wheels it has kept) when pyproject.toml's dependencies may have changed.
wheels="$work/wheels"
stamp=$(sha256sum pyproject.toml | cut -c1-16)
if [ "$(cat "$wheels/.complete" 2>/dev/null)" != "$stamp" ]; then
  say "wheelhouse in $wheels"
  python=.venv/bin/python
  [ -x "$python" ] || python=python3
  "$python" -m pip wheel -q --wheel-dir "$wheels" --find-links "$wheels" "torch==2.13.0" \
    ".[all]" setuptools wheel
  echo "$stamp" > "$wheels/.complete"
fi

offline=(--build-arg "BASE=$base" --build-arg "TORCH_SPEC=torch==2.13.0"
         --build-arg "PIP_OPTIONS=--no-index --find-links /wheels" -v "$wheels:/wheels:ro")
for role in server control worker; do
  say "robocopilot-$role:latest"
  podman build -q "${offline[@]}" --build-arg "ROLE=$role" -t "robocopilot-$role:latest" . \
    >/dev/null
done
say "robocopilot-postgres:latest"
podman build -q --build-arg "BASE=$base" -f scripts/images/postgres.Dockerfile \
  -t robocopilot-postgres:latest . >/dev/null
say "done"
