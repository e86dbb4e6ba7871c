"""docker-compose.yml is a valid compose file for the stack (no engine needed to check)."""

from __future__ import annotations

import os
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SECRETS = {"POSTGRES_PASSWORD": "pw", "ROBOCOPILOT_CONTROL_TOKEN": "rcp_c",
           "ROBOCOPILOT_WORKER_TOKEN": "rcp_w"}


def _compose(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in SECRETS}
    return subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), *args],
                          capture_output=True, text=True, env={**clean, **(env or {})},
                          cwd=ROOT, timeout=60)


def test_compose_file_validates_with_every_service() -> None:
    out = _compose("--profile", "gpu", "config", "--services", env=SECRETS)
    assert out.returncode == 0, out.stderr
    assert set(out.stdout.split()) == {"db", "server", "control", "worker", "worker-gpu"}
    volumes = _compose("config", "--volumes", env=SECRETS)
    assert set(volumes.stdout.split()) == {"pgdata", "artifacts", "outbox"}
    full = _compose("config", env=SECRETS).stdout
    assert full.count("healthcheck:") >= 2  # the database and the server
    assert "postgresql+psycopg://robocopilot:pw@db/robocopilot" in full
    assert "127.0.0.1:8420" in full or "host_ip: 127.0.0.1" in full
    assert "capabilities:" in full and "nvidia" in full
    # One image per role, each from its role's extra.
    for service, role in (("server", "server"), ("control", "control"), ("worker", "worker")):
        assert f"robocopilot-{role}:latest" in full, service
    assert full.count("ROLE: server") == 1 and full.count("ROLE: worker") == 2


def test_compose_refuses_to_start_without_its_secrets() -> None:
    out = _compose("config")
    assert out.returncode != 0
    assert "POSTGRES_PASSWORD" in out.stderr


def test_the_image_builds_from_files_that_exist() -> None:
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), src


def test_the_image_holds_every_package_the_project_installs() -> None:
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = setuptools["package-dir"]  # folders shipped under another package's name
    sources = {mapped.get(p, p.split(".")[0]) for p in setuptools["packages"]}
    copied = {src for line in (ROOT / "Dockerfile").read_text().splitlines()
              if line.startswith("COPY ") for src in line.split()[1:-1]}
    assert {"web", "migrations", "server", "control"} <= sources
    assert sources <= copied, sources - copied
