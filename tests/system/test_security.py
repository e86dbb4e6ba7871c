"""Security of a freshly started `robocopilot server` process, as a lab would install it:
loopback only, no default secret (a random admin token, readable by the account alone),
tokens never stored in the clear, nothing readable without a token."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from services import free_port, listening_addresses

from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system


def _start(data: Path, port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "server", "--port", str(port)],
        env={**os.environ, "ROBOCOPILOT_DATA_DIR": str(data)},
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, "server exited"
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/v1/health").status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.2)


def test_a_fresh_server_is_closed_by_default(tmp_path: Path) -> None:
    secrets = []
    for name in ("lab-a", "lab-b"):
        data, port = tmp_path / name, free_port()
        proc = _start(data, port)
        try:
            # Bound to loopback only, although nothing was configured.
            assert listening_addresses(port) == {"127.0.0.1"}
            url = f"http://127.0.0.1:{port}/api/v1"
            # Nothing but the health check answers without a token.
            for path in ("/sessions", "/episodes", "/jobs", "/robots", "/tokens", "/whoami"):
                assert httpx.get(url + path).status_code == 401, path
            assert httpx.get(url + "/events").status_code == 401
            # The bootstrap admin token: random, for the account alone, and it works.
            token_file = data / "admin-token"
            assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
            secret = token_file.read_text().strip()
            me = httpx.get(url + "/whoami", headers={"Authorization": f"Bearer {secret}"})
            assert me.status_code == 200 and me.json()["role"] == "admin"
            secrets.append(secret)
            # Tokens are kept as digests: no secret appears anywhere in the database file.
            operator = manage.create_token(Settings(data_dir=data), Role.OPERATOR, "op")
            assert httpx.get(url + "/whoami", headers={
                "Authorization": f"Bearer {operator}"}).status_code == 200
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        stored = b"".join(p.read_bytes() for p in data.glob("robocopilot.db*"))
        assert secret.encode() not in stored and operator.encode() not in stored
        # A restart creates no second admin token.
        before = token_file.read_text()
        proc = _start(data, port)
        proc.terminate()
        proc.wait(timeout=30)
        assert token_file.read_text() == before
    assert secrets[0] != secrets[1]  # no default secret shared between installations
