"""The stack deployed from its images: scripts/images.sh builds them with podman (a base
from Debian's packages, a wheelhouse made on this host, no registry), podman-compose
brings docker-compose.yml up (PostgreSQL, the server as two processes, the control
process on the simulation, two training workers), one autopilot round is taught through
the containers from outside, and the database then holds the round's episodes and the
policies its trainings made. Skipped where podman cannot run; docs/deployment.md has its
wall time."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from services import free_port

pytestmark = [pytest.mark.slow, pytest.mark.system]

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "scripts" / "images" / "containers.conf"
WARMUP, PER_ROUND = 2, 2
# Little training: the point is the path through the containers, not a good policy.
PRESETS = """
[systest]
description = "a few steps of a two-level U-Net"
finetune_steps = 40
[systest.params]
config = "small"
steps = 80
val_fraction = 0.0
policy = { down_dims = [32, 64] }
"""


def _why_podman_cannot_run() -> str | None:
    missing = [tool for tool in ("podman", "podman-compose", "debootstrap")
               if shutil.which(tool) is None and not Path(f"/usr/sbin/{tool}").exists()]
    if missing:
        return (f"{', '.join(missing)} not installed (Debian packages podman, "
                "podman-compose, debootstrap)")
    if os.geteuid() != 0:
        return "podman's images are built as root here (debootstrap, rootful podman)"
    info = subprocess.run(["podman", "info"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "CONTAINERS_CONF": str(CONF)})
    if info.returncode != 0:
        return f"podman cannot run here: {info.stderr.strip()[-300:]}"
    return None


def _remove_stale_stacks(env: dict[str, str]) -> None:
    """What a run killed before its teardown left: its containers, volumes and network."""
    def podman(*args: str) -> list[str]:
        return subprocess.run(["podman", *args], env=env, capture_output=True, text=True,
                              timeout=300).stdout.split()

    if containers := podman("ps", "-aq", "--filter", "name=rcp-systest-"):
        podman("rm", "-f", *containers)
    for kind in ("volume", "network"):
        if stale := [n for n in podman(kind, "ls", "-q") if n.startswith("rcp-systest-")]:
            podman(kind, "rm", *stale)


def _until(check, what: str, limit: float) -> None:
    """Waits for ``check()``; the limit guards against a hang, it measures nothing."""
    deadline = time.monotonic() + limit
    while not check():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(1.0)


def test_the_stack_from_its_images_teaches_a_round_through_the_containers(
        tmp_path: Path) -> None:
    why = _why_podman_cannot_run()
    if why is not None:
        pytest.skip(why)
    env = {**os.environ, "CONTAINERS_CONF": str(CONF)}
    _remove_stale_stacks(env)
    started = time.monotonic()
    build = subprocess.run([str(ROOT / "scripts" / "images.sh"), str(ROOT / ".images")],
                           env=env, capture_output=True, text=True, timeout=3600)
    assert build.returncode == 0, build.stderr[-4000:]
    built = time.monotonic() - started

    (tmp_path / "presets").mkdir()
    (tmp_path / "presets" / "presets.toml").write_text(PRESETS)
    override = tmp_path / "compose.systest.yml"
    override.write_text(
        "services:\n"
        "  server:\n"
        "    environment:\n"
        "      ROBOCOPILOT_TRAINING_PRESETS: /presets/presets.toml\n"
        "    volumes:\n"
        f"      - {tmp_path / 'presets'}:/presets:ro\n"
        # Two workers: podman-compose 1.0 takes replicas, not --scale.
        "  worker:\n"
        "    deploy:\n"
        "      replicas: 2\n")
    port = free_port()
    env.update(POSTGRES_PASSWORD=secrets.token_hex(16),
               ROBOCOPILOT_POSTGRES_IMAGE="robocopilot-postgres:latest",
               ROBOCOPILOT_PORT=str(port), ROBOCOPILOT_VISER_PORT=str(free_port()),
               ROBOCOPILOT_CONTROL_TOKEN="unset", ROBOCOPILOT_WORKER_TOKEN="unset",
               # The server as two processes on its one address, relaying their events.
               ROBOCOPILOT_SERVER_PROCESSES="2")
    project = f"rcp-systest-{secrets.token_hex(3)}"
    compose = ["podman-compose", "-p", project, "-f", str(ROOT / "docker-compose.yml"),
               "-f", str(override)]

    def run(*args: str, limit: float = 600) -> subprocess.CompletedProcess[str]:
        out = subprocess.run([*compose, *args], env=env, capture_output=True, text=True,
                             timeout=limit, cwd=ROOT)
        assert out.returncode == 0, f"{args}: {out.stdout[-3000:]}\n{out.stderr[-3000:]}"
        return out

    def inside(container: str, *command: str) -> str:
        """A command in the container (podman exec: podman-compose's own exec prints its
        lines beside the command's); ``container``: service_N, as podman-compose names."""
        out = subprocess.run(["podman", "exec", f"{project}_{container}", *command], env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, f"{command}: {out.stderr[-3000:]}"
        return out.stdout.strip()

    def psql(query: str) -> str:
        return inside("db_1", "psql", "-U", "robocopilot", "-d", "robocopilot", "-tAc", query)

    url = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        try:
            return httpx.get(f"{url}/api/v1/health", timeout=3).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        run("up", "-d", "db", "server")
        _until(healthy, "the server's health answered through its published port", 600)

        def token(role: str) -> str:
            return inside("server_1", "robocopilot", "token", "create", "--role", role,
                          "--name", f"systest-{role}", "--operator", "systest")

        serving = inside("server_1", "python", "-c", (  # (this command's own not counted)
            "import os, pathlib; print(sum(b'spawn_main' in p.read_bytes() "
            "for p in pathlib.Path('/proc').glob('[0-9]*/cmdline') "
            "if p.parent.name != str(os.getpid())))"))
        assert serving == "2", f"{serving} server worker processes"
        env.update(ROBOCOPILOT_CONTROL_TOKEN=token("control"),
                   ROBOCOPILOT_WORKER_TOKEN=token("worker"))
        operator = token("operator")
        run("up", "-d", "control", "worker")
        running = subprocess.run(["podman", "ps", "--filter", f"name={project}",
                                  "--format", "{{.Names}}"], env=env, capture_output=True,
                                 text=True, timeout=60).stdout.split()
        assert sum("worker" in name for name in running) == 2, running

        taught = subprocess.run(
            [sys.executable, "-m", "robocopilot.cli", "autopilot", "--server", url,
             "--token", operator, "--task", "pick", "--warmup", str(WARMUP),
             "--episodes-per-round", str(PER_ROUND), "--max-rounds", "1",
             "--preset", "systest", "--no-batched", "--json", "--quiet"],
            env=env, capture_output=True, text=True, timeout=3000)
        assert taught.returncode == 0, taught.stdout[-3000:] + taught.stderr[-3000:]
        result = json.loads(taught.stdout.strip().splitlines()[-1])
        assert [r["kind"] for r in result["rows"]] == ["warmup", "dagger"]

        # What the round left in PostgreSQL, read in the database's own container.
        session = result["session_id"]
        assert psql(f"select count(*) from episodes where session_id = '{session}'") == \
            str(WARMUP + PER_ROUND)
        trained = {r["trained_policy_id"] for r in result["rows"]}
        assert None not in trained and len(trained) == 2
        stored = psql("select id from policies where checkpoint_sha256 is not null")
        assert trained <= set(stored.split())
        jobs = psql("select status from training_jobs").split()
        assert jobs and set(jobs) == {"succeeded"}, jobs
        # Trained in the worker containers: a worker is named after its host, and a
        # container's host name is its own.
        hosts = {inside(f"worker_{n}", "cat", "/etc/hostname") for n in (1, 2)}
        trainers = psql("select distinct worker from training_jobs").split()
        assert trainers and all(t.rsplit("-", 1)[0] in hosts for t in trainers), \
            (trainers, hosts)
    finally:
        names = subprocess.run(["podman", "ps", "-a", "--filter", f"name={project}",
                                "--format", "{{.Names}}"], env=env, capture_output=True,
                               text=True, timeout=60).stdout.split()
        for name in names:  # each container's log, for a failure's reader
            logs = subprocess.run(["podman", "logs", name], env=env, capture_output=True,
                                  text=True, timeout=120)
            (tmp_path / f"{name}.log").write_text(logs.stdout + logs.stderr)
        subprocess.run([*compose, "down", "-v"], env=env, capture_output=True, timeout=600,
                       cwd=ROOT)
    print(f"images {built:.0f} s, stack and round {time.monotonic() - started - built:.0f} s")
