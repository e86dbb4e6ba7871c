"""The server killed during a round, with real processes: `robocopilot server` and
`robocopilot control` on the simulation. The control process finishes and records the
episode it was running, keeps it in its outbox while the server is away, uploads it once
the server is back (exactly once), and goes on taking commands."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from services import free_port

from contract.recorder import PARTIAL_PREFIX
from control.link.server import UPLOADED_MARK
from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system


def _wait(what: str, check: Callable[[], Any], timeout: float = 900.0) -> Any:
    """Waits for ``check()``; the limit guards against a hang (a real-time episode on a
    loaded machine runs its loop at a tenth of its rate, and takes that much longer)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if result := check():
                return result
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


class _Processes:
    def __init__(self, tmp: Path) -> None:
        self.data, self.outbox, self.port = tmp / "data", tmp / "outbox", free_port()
        settings = Settings(data_dir=self.data)
        manage.db_upgrade(settings)
        self.tokens = {role: manage.create_token(settings, role, f"t-{role.value}",
                                                 operator="p")
                       for role in (Role.OPERATOR, Role.CONTROL)}
        self.url = f"http://127.0.0.1:{self.port}"
        self.api = httpx.Client(base_url=self.url + "/api/v1", timeout=10, headers={
            "Authorization": f"Bearer {self.tokens[Role.OPERATOR]}"})
        self.server: subprocess.Popen[bytes] | None = None
        self.control: subprocess.Popen[bytes] | None = None
        self.logs = tmp

    def start_server(self) -> None:
        log = (self.logs / "server.log").open("ab")
        self.server = subprocess.Popen(
            [sys.executable, "-m", "robocopilot.cli", "server", "--port", str(self.port)],
            env={**os.environ, "ROBOCOPILOT_DATA_DIR": str(self.data)},
            stdout=log, stderr=subprocess.STDOUT)
        _wait("the server", lambda: httpx.get(f"{self.url}/api/v1/health").status_code == 200)

    def kill_server(self) -> None:
        assert self.server is not None
        self.server.send_signal(signal.SIGKILL)
        self.server.wait(timeout=10)

    def start_control(self) -> None:
        self.control = subprocess.Popen(
            [sys.executable, "-m", "robocopilot.cli", "control", "--task", "pick",
             "--operator", "simulated", "--policy", "scripted-degraded", "--realtime",
             "--server", self.url, "--robot-name", "sim-1", "--out", str(self.outbox)],
            env={**os.environ, "ROBOCOPILOT_CONTROL_TOKEN": self.tokens[Role.CONTROL]},
            stdout=(self.logs / "control.log").open("ab"), stderr=subprocess.STDOUT)

    def close(self) -> None:
        for proc in (self.control, self.server):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=60)


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[_Processes]:
    p = _Processes(tmp_path)
    try:
        yield p
    finally:
        p.close()


def _finished(outbox: Path) -> list[Path]:
    return [d for d in outbox.iterdir() if d.is_dir() and not d.name.startswith(
        (PARTIAL_PREFIX, "."))] if outbox.is_dir() else []


def test_the_server_dies_mid_episode_and_nothing_is_lost(stack: _Processes) -> None:
    stack.start_server()
    stack.start_control()
    session_id = stack.api.post("/sessions", json={"name": "outage", "task": "pick"}
                                ).json()["id"]
    robot = _wait("the robot to register", lambda: stack.api.get("/robots").json())[0]

    def start_episode() -> None:
        assert stack.api.post(f"/robots/{robot['id']}/commands", json={
            "kind": "start_episode", "payload": {"session_id": session_id}}).status_code == 201

    start_episode()
    _wait("the episode to start", lambda: stack.api.get(f"/robots/{robot['id']}").json()
          ["state"].get("mode") in ("policy", "teleop"))
    time.sleep(1.0)
    stack.kill_server()  # mid-episode

    # The control process carries on: the episode is finished and kept in the outbox.
    [episode] = _wait("the episode to be recorded", lambda: _finished(stack.outbox))
    time.sleep(2.0)
    assert stack.control is not None and stack.control.poll() is None
    assert not (episode / UPLOADED_MARK).exists()

    stack.start_server()
    _wait("the upload after the restart", lambda: (episode / UPLOADED_MARK).exists())
    stored = stack.api.get("/episodes", params={"session_id": session_id}).json()
    assert len(stored) == 1

    # And it still takes the console's commands: a second episode lands too, once each.
    start_episode()
    _wait("the second episode", lambda: len(stack.api.get(
        "/episodes", params={"session_id": session_id}).json()) == 2)
    time.sleep(2.0)  # a late duplicate upload would show up here
    stored = stack.api.get("/episodes", params={"session_id": session_id}).json()
    assert len(stored) == 2 and len({e["content_hash"] for e in stored}) == 2
    assert stack.control.poll() is None
    stack.control.terminate()
    assert stack.control.wait(timeout=60) == 0
