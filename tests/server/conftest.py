"""Server test fixtures: real SQLite files and a real PostgreSQL cluster, started once per
test session (per xdist worker) in a temp dir on a free loopback port, one fresh database
per test module."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from fastapi.testclient import TestClient

from server import manage
from server.models import Role
from server.settings import Settings

PG_USER = "postgres"  # initdb refuses root, so the cluster runs as this account


def _pg_bin(name: str) -> str:
    found = shutil.which(name) or next(
        iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), reverse=True)), None)
    if found is None:
        pytest.fail(f"PostgreSQL's {name} was not found on PATH or in "
                    "/usr/lib/postgresql/*/bin: install the postgresql package "
                    "(.ci/run does so)", pytrace=False)
    return found


def _as_pg_user(cmd: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return cmd
    try:
        pwd.getpwnam(PG_USER)
    except KeyError:
        pytest.fail(f"running as root needs a {PG_USER!r} account for the test cluster",
                    pytrace=False)
    return ["runuser", "-u", PG_USER, "--", *cmd]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture(scope="session")
def pg_server() -> Iterator[str]:
    """Base URL (no database) of a throwaway PostgreSQL cluster."""
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    root = Path(tempfile.mkdtemp(prefix="robocopilot-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, PG_USER)
    data, port = root / "data", _free_port()
    subprocess.run(_as_pg_user([initdb, "-D", str(data), "-U", "postgres", "-A", "trust",
                                "-E", "UTF8", "--no-sync"]),
                   check=True, capture_output=True)
    options = (f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off "
               "-c synchronous_commit=off -c full_page_writes=off -c max_connections=300")
    subprocess.run(_as_pg_user([pg_ctl, "-D", str(data), "-o", options, "-l",
                                str(root / "log"), "-w", "-t", "60", "start"]),
                   check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}"
    finally:
        subprocess.run(_as_pg_user([pg_ctl, "-D", str(data), "-m", "immediate", "stop"]),
                       capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


def new_pg_database(base_url: str) -> str:
    name = f"t_{uuid.uuid4().hex[:12]}"
    plain = base_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(f"{plain}/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{base_url}/{name}"


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest,
                 tmp_path_factory: pytest.TempPathFactory) -> str:
    """An empty database of each kind, fresh per test module."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'robocopilot.db'}"
    return new_pg_database(request.getfixturevalue("pg_server"))


@pytest.fixture(scope="module")
def settings(database_url: str, tmp_path_factory: pytest.TempPathFactory) -> Settings:
    s = Settings(data_dir=tmp_path_factory.mktemp("data"), database_url=database_url,
                 max_upload_bytes=2_000_000, lease_seconds=30)
    manage.db_upgrade(s)
    return s


@pytest.fixture(scope="module")
def tokens(settings: Settings) -> dict[Role, str]:
    return {role: manage.create_token(settings, role, f"test-{role.value}",
                                      operator=f"{role.value}-person")
            for role in Role}


@pytest.fixture(scope="module")
def client(settings: Settings) -> Iterator[TestClient]:
    from server.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c
