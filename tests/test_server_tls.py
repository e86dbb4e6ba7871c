"""`robocopilot server` off loopback: refused in clear text unless asked for, served over TLS
with a certificate of its own (uvicorn's), and behind a trusted proxy each client counted
at its own address; on real processes."""

from __future__ import annotations

import os
import shutil
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from services import free_port, self_signed_cert

from server.manage import exposure_problem, is_loopback
from server.settings import Settings


def _server(tmp_path: Path, *args: str, **env_extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "data"), **env_extra}
    env.pop("ROBOCOPILOT_DATABASE_URL", None)
    return subprocess.Popen([sys.executable, "-m", "robocopilot.cli", "server", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def test_serving_off_loopback_in_clear_text_is_refused_unless_asked_for(
        tmp_path: Path) -> None:
    proc = _server(tmp_path, "--host", "0.0.0.0", "--port", str(free_port()))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert "--tls-cert" in out and "--insecure" in out, out
    loopback = Settings(data_dir=tmp_path)
    assert exposure_problem(loopback, insecure=False) is None
    lan = loopback.model_copy(update={"host": "192.168.1.20"})
    assert exposure_problem(lan, insecure=False) is not None
    assert exposure_problem(lan, insecure=True) is None
    assert is_loopback("::1") and is_loopback("localhost") and not is_loopback("robot.lab")


def test_half_a_tls_configuration_is_refused(tmp_path: Path) -> None:
    cert = tmp_path / "cert.pem"
    cert.write_text("not used")
    with pytest.raises(ValueError, match="both a certificate and its key"):
        Settings(data_dir=tmp_path, tls_certfile=cert)
    with pytest.raises(ValueError, match="does not exist"):
        Settings(data_dir=tmp_path, tls_certfile=cert, tls_keyfile=tmp_path / "missing.pem")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl for a test cert")
def test_the_server_serves_https_with_its_certificate(tmp_path: Path) -> None:
    cert, key = self_signed_cert(tmp_path)
    port = free_port()
    proc = _server(tmp_path, "--port", str(port), "--tls-cert", str(cert), "--tls-key",
                   str(key))
    try:
        trust = ssl.create_default_context(cafile=str(cert))
        _until_healthy(proc, f"https://127.0.0.1:{port}", verify=trust)
        answer = httpx.get(f"https://127.0.0.1:{port}/api/v1/health", verify=trust)
        assert answer.status_code == 200
        with pytest.raises(httpx.HTTPError):  # clear HTTP gets no answer from it
            httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=5).raise_for_status()
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _until_healthy(proc: subprocess.Popen[str], url: str, **client: object) -> None:
    hang = time.monotonic() + 180  # it migrates a fresh database first
    with httpx.Client(timeout=5, **client) as c:  # type: ignore[arg-type]
        while True:
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert time.monotonic() < hang, "the server never listened"
            try:
                if c.get(url + "/api/v1/health").status_code == 200:
                    return
            except httpx.ConnectError:
                pass
            time.sleep(0.2)


@pytest.mark.parametrize("trusted", [True, False])
def test_behind_a_trusted_proxy_the_limiter_counts_each_client_on_its_own(
        tmp_path: Path, trusted: bool) -> None:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    args = ["--port", str(port), *(["--trusted-proxy", "127.0.0.1"] if trusted else [])]
    proc = _server(tmp_path, *args, ROBOCOPILOT_LOGIN_MAX_FAILURES="2")
    try:
        _until_healthy(proc, url)

        def guess(client: str) -> int:
            return httpx.get(url + "/api/v1/whoami", timeout=10, headers={
                "Authorization": "Bearer rcp_guess", "X-Forwarded-For": client}).status_code

        assert [guess("10.0.0.1") for _ in range(3)] == [401, 401, 429]
        # Another client behind the proxy has its own count when the proxy is trusted;
        # else the header is not believed (anyone could forge it) and all are one address.
        assert guess("10.0.0.2") == (401 if trusted else 429)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
