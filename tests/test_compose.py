"""docker-compose.yml is a valid compose file for the stack (no engine needed to check)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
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


def _requirements(role: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "scripts/images/requirements.py"), role],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_each_image_installs_its_roles_dependencies_before_the_code() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    names = {role: {re.split(r"[\[<>=;! ]", line, maxsplit=1)[0]
                    for line in _requirements(role).stdout.splitlines()}
             for role in ("server", "control", "worker", "all")}
    base = {re.split(r"[<>=]", r, maxsplit=1)[0] for r in project["dependencies"]}
    assert base <= names["server"] and "fastapi" in names["server"]
    assert "torch" not in names["server"] and "mujoco" not in names["server"]
    # The worker's extra names the control extra: resolved, not passed to pip as itself.
    assert {"torch", "mujoco", "pin", "matplotlib"} <= names["worker"]
    assert names["all"] == names["server"] | names["worker"]
    assert not any(n.startswith("robocopilot") for ns in names.values() for n in ns)
    assert len(extras["control"]) + len(base) == len(names["control"])
    # In the Dockerfile the dependencies' layer comes before any of the code's.
    lines = (ROOT / "Dockerfile").read_text().splitlines()
    deps = next(i for i, ln in enumerate(lines) if "-r /tmp/requirements.txt" in ln)
    code = min(i for i, ln in enumerate(lines) if ln.startswith(("COPY contract",
                                                                 "COPY README")))
    assert deps < code
    unknown = _requirements("gpu")
    assert unknown.returncode != 0 and "no extra 'gpu'" in unknown.stderr
