"""Packages by role: the console server's machine installs, and imports, no torch, MuJoCo or
Pinocchio; every extra a README command relies on is declared."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
from services import free_port

ROOT = Path(__file__).resolve().parent.parent
HEAVY = {"torch", "mujoco", "pin", "viser", "python-can", "yourdfpy", "matplotlib"}


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _name(requirement: str) -> str:
    return re.split(r"[\[<>=!~; ]", requirement, maxsplit=1)[0].strip().lower()


def _closure(extras: list[str]) -> set[str]:
    """Distribution names a `pip install ".[extras]"` asks for, through self-references."""
    project = _project()
    names = {_name(r) for r in project["dependencies"]}
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for req in project["optional-dependencies"][extra]:
            if _name(req) == "robocopilot":
                todo += re.search(r"\[(.*)\]", req).group(1).split(",")  # type: ignore[union-attr]
            else:
                names.add(_name(req))
    return names


def test_the_server_extra_declares_nothing_heavy_and_all_holds_every_role() -> None:
    server = _closure(["server"])
    assert not server & HEAVY, server & HEAVY
    assert {"fastapi", "sqlalchemy", "httpx"} <= server
    assert {"torch", "mujoco", "pin", "greenlet"} <= _closure(["control"])
    everything = _closure(["all"])
    for role in ("server", "control", "worker"):
        assert _closure([role]) <= everything, role
    assert everything <= _closure(["dev"])


def test_the_setup_script_installs_every_role_by_default() -> None:
    script = (ROOT / "scripts" / "setup-env.sh").read_text()
    assert 'extras="${1:-all}"' in script


def test_a_server_process_serves_the_console_without_torch_mujoco_or_pinocchio(
        tmp_path: Path) -> None:
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "data")}
    cli = [sys.executable, "-m", "robocopilot.cli"]
    subprocess.run([*cli, "db", "upgrade"], env=env, check=True, capture_output=True,
                   timeout=300)
    port = free_port()
    # -X importtime: every module the process imports, as it imports it, on stderr (to a
    # file: the log outgrows a pipe nobody reads while the server runs).
    log = tmp_path / "imports.log"
    with log.open("w") as stderr:
        proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "robocopilot.cli",
                                 "server", "--port", str(port)], env=env,
                                stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        page = None
        deadline = time.monotonic() + 300  # a hang, not a speed limit
        while page is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2).raise_for_status()
                page = httpx.get(f"http://127.0.0.1:{port}/", timeout=5)
            except httpx.HTTPError:
                time.sleep(0.2)
        assert page is not None and page.status_code == 200 and "<html" in page.text.lower()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    err = log.read_text()
    imported = {m.group(1).split(".")[0]
                for m in re.finditer(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)", err, re.M)}
    assert "fastapi" in imported and "sqlalchemy" in imported  # the log is read right
    assert not imported & {"torch", "mujoco", "pinocchio", "viser", "can", "matplotlib"}, (
        imported & {"torch", "mujoco", "pinocchio", "viser", "can", "matplotlib"})
