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


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_on_disk_is_in_the_list_the_wheel_is_built_from() -> None:
    from setuptools import find_namespace_packages

    listed = set(_setuptools()["packages"])
    on_disk = set(find_namespace_packages(
        where=str(ROOT), include=["robocopilot*", "contract*", "control*", "server*",
                                  "learning*"]))
    assert on_disk - listed == set()  # a new subpackage would be missing from the wheel
    shipped_folders = _setuptools()["package-dir"]
    assert listed - on_disk == set(shipped_folders) | {"server.migrations.versions"}


def test_the_wheel_serves_the_console_and_migrates_from_its_own_files(
        tmp_path: Path) -> None:
    """Built and unpacked, not installed in place: the server package finds the console's
    page and the migrations inside itself, as in an image."""
    import zipfile

    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(tmp_path / "dist"), str(ROOT)],
                   check=True, capture_output=True, timeout=600)
    wheel = next((tmp_path / "dist").glob("robocopilot-*.whl"))
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    names = {p.relative_to(site).as_posix() for p in site.rglob("*") if p.is_file()}
    for page in ("index.html", "console.css", *(f"js/{p.name}"
                                                for p in (ROOT / "web" / "js").glob("*.js"))):
        assert f"server/web/{page}" in names, page
    for migration in (ROOT / "migrations" / "versions").glob("*.py"):
        assert f"server/migrations/versions/{migration.name}" in names, migration.name
    assert {"server/migrations/env.py", "server/migrations/script.py.mako"} <= names
    # The unpacked wheel, alone on the path, migrates a database and serves the page.
    db = tmp_path / "data"
    db.mkdir()
    probe = ("from server import app, migrate; from server.settings import Settings; "
             "s = Settings(); migrate.upgrade(s.sqlalchemy_url); "
             "print(app.WEB_DIR, migrate.MIGRATIONS_DIR)")
    env = {**os.environ, "PYTHONPATH": str(site), "ROBOCOPILOT_DATA_DIR": str(db)}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    web, migrations = out.stdout.split()
    assert Path(web) == site / "server" / "web"
    assert Path(migrations) == site / "server" / "migrations"
    assert (db / "robocopilot.db").is_file()
