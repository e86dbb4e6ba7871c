"""Real services the tests start: a throwaway PostgreSQL cluster from the machine's
initdb/pg_ctl, and free loopback ports (importable: tests/ is on sys.path)."""

from __future__ import annotations

import contextlib
import glob
import ipaddress
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import psycopg
import pytest
import uvicorn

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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class Cluster:
    root: Path
    port: int

    @property
    def url(self) -> str:
        """Base URL, without a database name."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}"

    def _ctl(self, *args: str) -> None:
        subprocess.run(_as_pg_user([_pg_bin("pg_ctl"), "-D", str(self.root / "data"), *args]),
                       check=True, capture_output=True)

    def start(self) -> None:
        options = (f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} "
                   "-c fsync=off -c synchronous_commit=off -c full_page_writes=off "
                   "-c max_connections=300")
        self._ctl("-o", options, "-l", str(self.root / "log"), "-w", "-t", "60", "start")

    def stop(self, mode: str = "fast") -> None:
        self._ctl("-m", mode, "-w", "-t", "60", "stop")


@contextmanager
def cluster() -> Iterator[Cluster]:
    root = Path(tempfile.mkdtemp(prefix="robocopilot-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, PG_USER)
    subprocess.run(_as_pg_user([_pg_bin("initdb"), "-D", str(root / "data"), "-U", "postgres",
                                "-A", "trust", "-E", "UTF8", "--no-sync"]),
                   check=True, capture_output=True)
    c = Cluster(root, free_port())
    c.start()
    try:
        yield c
    finally:
        subprocess.run(_as_pg_user([_pg_bin("pg_ctl"), "-D", str(root / "data"), "-m",
                                    "immediate", "stop"]), capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


def new_pg_database(base_url: str) -> str:
    name = f"t_{uuid.uuid4().hex[:12]}"
    plain = base_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(f"{plain}/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{base_url}/{name}"


class ServerThread:
    """The server under a real uvicorn in a background thread, on a free loopback port."""

    def __init__(self, settings: Settings, port: int | None = None) -> None:
        from server.app import create_app

        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1",
                                                    port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ServerThread:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, \
                "uvicorn did not start"
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


def listening_addresses(port: int) -> set[str]:
    """The addresses something on this machine listens on at TCP ``port`` (Linux /proc)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for row in f.read().splitlines()[1:]:
                local, state = row.split()[1], row.split()[3]
                address, hex_port = local.split(":")
                if state != "0A" or int(hex_port, 16) != port:  # 0A: LISTEN
                    continue
                raw = bytes.fromhex(address)
                # /proc prints each 32-bit word in host (little-endian) order.
                words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                found.add(str(ipaddress.ip_address(words)))
    return found


def wait_while_moving(done: Callable[[], bool], progress: Callable[[], object], what: str,
                      stall: float = 90.0, poll: float = 0.5) -> None:
    """Wait until ``done()``. Fails only when ``progress()`` (a snapshot of what the work
    changes as it goes: bytes written, a job's progress, the robot's mode) stays the same
    for ``stall`` s: a hang, not a machine slowed down by other work."""
    start = since = time.monotonic()
    last = progress()
    seen = [(0.0, last)]  # the last changes, for the failure's message
    while not done():
        now = progress()
        if now != last:
            last, since = now, time.monotonic()
            seen = [*seen[-9:], (since - start, now)]
        if time.monotonic() - since >= stall:
            changes = "\n".join(f"  {t:7.1f} s: {snapshot!r}" for t, snapshot in seen)
            raise AssertionError(f"{what}: nothing moved for {stall:.0f} s; the last "
                                 f"changes:\n{changes}")
        time.sleep(poll)


def tree_size(root: Path) -> tuple[int, int]:
    """Files and bytes under ``root`` (0, 0 when it does not exist): a recorder's progress."""
    # os.walk, not rglob: the recorder renames and removes folders while this walks them,
    # and os.walk skips a folder that is gone where rglob raises.
    sizes = []
    for folder, _, files in os.walk(root):
        for name in files:
            with contextlib.suppress(FileNotFoundError):
                sizes.append(os.stat(os.path.join(folder, name)).st_size)
    return len(sizes), sum(sizes)


def self_signed_cert(folder: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 and its key, valid for a day (openssl)."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True,
                   capture_output=True)
    return cert, key
