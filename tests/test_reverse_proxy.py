"""The stack behind the documented TLS reverse proxy (docs/nginx.conf, Debian's nginx), on
real processes: the console's API over HTTPS, its event stream as events happen, uploads
bounded by the server itself, the login limiter counting the client's own address (a
forged X-Forwarded-For gets nothing), and the 3D view's websocket with an operator's login
through TLS."""

from __future__ import annotations

import hashlib
import os
import shutil
import ssl
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from services import free_port, self_signed_cert
from srvtest import record_episode

from contract.episode import pack

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists()
                                  else None)
CONFIG = Path(__file__).resolve().parents[1] / "docs" / "nginx.conf"

pytestmark = [
    pytest.mark.skipif(NGINX is None, reason="needs Debian's nginx (scripts/test.sh installs "
                                             "it)"),
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl for a cert"),
]


def render(cert: Path, key: Path, ports: dict[str, int]) -> str:
    """docs/nginx.conf with its EDIT values set for this test, each found where the
    document says it is (a changed document fails here, not silently)."""
    text = CONFIG.read_text()
    for old, new, count in (
            ("listen 443 ssl;", f"listen 127.0.0.1:{ports['console']} ssl;", 1),
            ("listen 8443 ssl;", f"listen 127.0.0.1:{ports['view']} ssl;", 1),
            ("/etc/ssl/robocopilot/cert.pem", str(cert), 2),
            ("/etc/ssl/robocopilot/key.pem", str(key), 2),
            ("http://127.0.0.1:8420;", f"http://127.0.0.1:{ports['server']};", 1),
            ("http://127.0.0.1:8080;", f"http://127.0.0.1:{ports['viser']};", 1)):
        assert text.count(old) == count, f"docs/nginx.conf: {old!r}"
        text = text.replace(old, new)
    return text


@pytest.fixture
def proxied(tmp_path: Path) -> Iterator[dict]:
    """A server process (clear text on loopback, trusting the proxy) behind nginx."""
    cert, key = self_signed_cert(tmp_path)
    ports = {name: free_port() for name in ("console", "view", "server", "viser")}
    site = tmp_path / "robocopilot.conf"
    site.write_text(render(cert, key, ports))
    prefix = tmp_path / "nginx"
    prefix.mkdir()
    main = tmp_path / "nginx-main.conf"
    main.write_text(f"daemon off;\nworker_processes 1;\npid {prefix / 'nginx.pid'};\n"
                    f"error_log {prefix / 'error.log'} info;\nevents {{}}\n"
                    f"http {{\n  access_log off;\n  client_body_temp_path {prefix};\n"
                    f"  proxy_temp_path {prefix};\n  include {site};\n}}\n")
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "data"),
           "ROBOCOPILOT_LOGIN_MAX_FAILURES": "2"}
    env.pop("ROBOCOPILOT_DATABASE_URL", None)
    server = subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "server", "--port", str(ports["server"]),
         "--trusted-proxy", "127.0.0.1"], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    assert NGINX is not None
    nginx = subprocess.Popen([NGINX, "-p", str(prefix), "-c", str(main)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = ssl.create_default_context(cafile=str(cert))
    base = f"https://127.0.0.1:{ports['console']}"
    try:
        _until_healthy(base, context, (server, nginx))
        yield {"base": base, "context": context, "ports": ports, "tmp": tmp_path,
               "data": tmp_path / "data", "env": env}
    finally:
        for proc in (nginx, server):
            proc.terminate()
            proc.wait(timeout=30)


def _until_healthy(base: str, context: ssl.SSLContext,
                   procs: tuple[subprocess.Popen[str], ...]) -> None:
    """Waits while both processes live and the health check has not answered (a hang
    ends in the test run's own timeout, never in a guessed one here)."""
    while True:
        for proc in procs:
            if proc.poll() is not None:
                out = proc.stdout.read() if proc.stdout else ""
                pytest.fail(f"{proc.args[0]} exited {proc.returncode}: {out}")
        try:
            if httpx.get(base + "/api/v1/health", verify=context, timeout=5).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)


def _token(env: dict[str, str], role: str) -> str:
    out = subprocess.run([sys.executable, "-m", "robocopilot.cli", "token", "create", "--role",
                          role, "--name", f"proxy-{role}"], env=env, capture_output=True,
                         text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_the_console_api_and_its_events_come_through_tls(proxied: dict) -> None:
    base, context = proxied["base"], proxied["context"]
    operator = _token(proxied["env"], "operator")
    with httpx.Client(base_url=base, verify=context, timeout=30) as client:
        who = client.get("/api/v1/whoami", headers={"Authorization": f"Bearer {operator}"})
        assert who.status_code == 200 and who.json()["role"] == "operator"
        # The event stream: an event published after the stream opened arrives through the
        # proxy while the stream stays open (a buffering proxy would hold it back).
        seen: list[str] = []
        opened = threading.Event()

        def listen() -> None:
            with client.stream("GET", "/api/v1/events", params={"token": operator},
                               timeout=httpx.Timeout(30, read=60)) as stream:
                opened.set()
                for line in stream.iter_lines():
                    seen.append(line)
                    if line == "event: session":
                        return

        reader = threading.Thread(target=listen, daemon=True)
        reader.start()
        assert opened.wait(30)
        made = client.post("/api/v1/sessions", json={"name": "proxied", "task": "pick"},
                           headers={"Authorization": f"Bearer {operator}"})
        assert made.status_code == 201, made.text
        reader.join(timeout=60)
        assert "event: session" in seen, seen


def test_uploads_are_bounded_by_the_server_not_the_proxy(proxied: dict) -> None:
    base, context = proxied["base"], proxied["context"]
    operator, control = _token(proxied["env"], "operator"), _token(proxied["env"], "control")
    with httpx.Client(base_url=base, verify=context, timeout=60) as client:
        made = client.post("/api/v1/sessions", json={"name": "p", "task": "pick"},
                           headers={"Authorization": f"Bearer {operator}"})
        assert made.status_code == 201, made.text
        archive = pack(record_episode(proxied["tmp"] / "rec", made.json()["id"]))
        stored = client.post("/api/v1/episodes", content=archive, params={
            "sha256": hashlib.sha256(archive).hexdigest()}, headers={
            "Authorization": f"Bearer {control}", "Content-Type": "application/x-tar"})
        assert stored.status_code == 201, stored.text
        # Over the JSON cap: the server's own 413, a problem document (not nginx's page).
        big = client.post("/api/v1/jobs", content=b" " * (2 << 20), headers={
            "Authorization": f"Bearer {operator}", "Content-Type": "application/json"})
        assert big.status_code == 413
        assert big.headers["content-type"].startswith("application/problem+json")


def test_a_forged_forwarded_for_does_not_escape_the_limiter(proxied: dict) -> None:
    base, context = proxied["base"], proxied["context"]

    def guess(forged: str) -> int:
        return httpx.get(base + "/api/v1/whoami", verify=context, timeout=30, headers={
            "Authorization": "Bearer rcp_guess", "X-Forwarded-For": forged}).status_code

    # Two failures lock the address out; the proxy passes the client's own address, so a
    # new forged one each time is the same client to the server.
    assert [guess(f"10.0.0.{i}") for i in range(1, 4)] == [401, 401, 429]


def test_the_3d_view_logs_an_operator_in_through_tls(proxied: dict) -> None:
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    from contract.view_token import ViewGrant, issue, new_key
    from control.operators.inputs import InputBus
    from control.view.login import ViewLogin
    from control.view.viser import RobotView

    key, robot_id = new_key(), "robot-1"
    view = RobotView(InputBus(), port=proxied["ports"]["viser"],
                     login=ViewLogin(lambda: (robot_id, key)))
    try:
        token = issue(key, ViewGrant(robot_id, "ada", time.time() + 300))
        url = f"wss://127.0.0.1:{proxied['ports']['view']}/login/{token}"
        with connect(url, ssl=proxied["context"], open_timeout=30, max_size=None,
                     subprotocols=[f"viser-v{viser.__version__}"]) as socket:  # type: ignore[list-item]
            camera = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(2.0, 0.0, 1.0),
                                         fov=1.0, near=0.01, far=100.0, image_height=480,
                                         image_width=640, look_at=(0.0, 0.0, 0.0),
                                         up_direction=(0.0, 0.0, 1.0))
            socket.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
            deadline = time.monotonic() + 60  # a hang, not a speed
            while list(view.gate.operators.values()) != ["ada"]:
                assert time.monotonic() < deadline, "the login never reached the view"
                time.sleep(0.01)
            # The login came through the proxy on the websocket's own path.
            [client_id] = view.server.get_clients()
            assert view._websocket_path(client_id) == f"/login/{token}"
    finally:
        view.close()
