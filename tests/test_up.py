"""`robocopilot up` as a newcomer runs it: real child processes, a real server, restarts."""

from __future__ import annotations

import os
import re
import shutil
import signal
import ssl
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from services import free_port, listening_addresses, self_signed_cert, wait_while_moving


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purpose.
    status = Path(f"/proc/{pid}/status")
    return not (status.exists() and "zombie" in status.read_text())


def _start_up(tmp_path: Path, port: int, viser: int) -> subprocess.Popen[str]:
    """`robocopilot up` on ``tmp_path``, its output readable line by line."""
    return subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "up", "--data-dir", str(tmp_path / "data"),
         "--port", str(port), "--viser-port", str(viser), "--exit-after", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)


def test_up_runs_the_stack_restarts_a_crashed_child_and_stops_cleanly(tmp_path: Path) -> None:
    port, viser = free_port(), free_port()
    proc = _start_up(tmp_path, port, viser)
    assert proc.stdout is not None
    lines: list[str] = []
    token = None
    pids: dict[str, int] = {}
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and (token is None or len(pids) < 3):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if m := re.search(r"operator token \(shown once\): (\S+)", line):
                token = m.group(1)
            if m := re.search(r"\[\s*(\w+)\] started \(pid (\d+)\)", line):
                pids[m.group(1)] = int(m.group(2))
        assert token is not None, "".join(lines)
        assert any(f"console:  http://127.0.0.1:{port}/" in x for x in lines)
        api = httpx.Client(base_url=f"http://127.0.0.1:{port}/api/v1",
                           headers={"Authorization": f"Bearer {token}"}, timeout=5)

        def robots() -> list[dict]:
            try:
                return api.get("/robots").json()
            except httpx.HTTPError:
                return []

        def reporting() -> bool:  # registered, and its first heartbeat is in
            return any(r["state"].get("mode") for r in robots())

        deadline = time.monotonic() + 60
        while not reporting() and time.monotonic() < deadline:
            time.sleep(0.5)
        [robot] = robots()
        assert robot["name"] == "sim-1" and robot["state"]["mode"] == "idle"
        assert robot["state"]["viser_url"] == f"http://127.0.0.1:{viser}"
        # Nothing is reachable from other machines unless configured so.
        assert listening_addresses(port) == {"127.0.0.1"}
        assert listening_addresses(viser) <= {"127.0.0.1", "::1"}
        assert listening_addresses(viser)
        # The server crashes: the supervisor brings it back, and the robot reconnects.
        os.kill(pids["server"], signal.SIGKILL)
        deadline = time.monotonic() + 60
        restarted = False
        while time.monotonic() < deadline and not restarted:
            line = proc.stdout.readline()
            lines.append(line)
            restarted = bool(re.search(r"\[\s*server\] started \(pid (\d+)\)", line))
        assert restarted, "".join(lines[-20:])
        deadline = time.monotonic() + 30
        while not robots() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert robots()
        child_pids = [int(p) for p in re.findall(r"started \(pid (\d+)\)", "".join(lines))]
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        lines.append(out)
    assert proc.returncode == 0, "".join(lines[-30:])
    assert not any(_alive(pid) for pid in child_pids)
    # Starting again resumes with the same data: no new operator token is printed.
    again = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "up", "--data-dir", str(tmp_path / "data"),
         "--port", str(port), "--viser-port", str(viser), "--exit-after", "3"],
        capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout[-2000:]
    assert "shown once" not in again.stdout


def test_children_do_not_outlive_a_killed_up(tmp_path: Path) -> None:
    # `up` killed hard (SIGKILL: no chance to stop its children) must not leave a server,
    # control process or worker running on.
    port, viser = free_port(), free_port()
    proc = _start_up(tmp_path, port, viser)
    assert proc.stdout is not None
    pids: dict[str, int] = {}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(pids) < 3:
        line = proc.stdout.readline()
        if not line:
            break
        if m := re.search(r"\[\s*(\w+)\] started \(pid (\d+)\)", line):
            pids[m.group(1)] = int(m.group(2))
    assert set(pids) == {"server", "control", "worker"}, pids
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 20
    while any(_alive(p) for p in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [name for name, p in pids.items() if _alive(p)]
    for p in pids.values():  # tidy up whatever a failure left behind
        if _alive(p):
            os.kill(p, signal.SIGKILL)
    assert not left, f"outlived up: {left}"


def test_a_stop_signal_is_a_flag_the_supervisor_stops_on(tmp_path: Path) -> None:
    """SIGTERM (a container stopping) or SIGINT while the children run: the supervisor
    notices within its poll and stops every child, whatever it was doing when it came."""
    import io
    import threading

    from robocopilot.up import Child, Supervisor

    out = io.StringIO()
    sup = Supervisor(out)
    child = sup.add(Child("sleeper", ["sleep", "60"], dict(os.environ)))
    previous = signal.signal(signal.SIGTERM, sup.request_stop)
    try:
        timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM))
        timer.start()
        started = time.monotonic()
        sup.watch(time.monotonic() + 30)
        assert time.monotonic() - started < 5
        sup.stop(grace=5)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert child.process is not None and child.process.returncode is not None
    assert "[sleeper] stopped" in out.getvalue()


def test_up_on_a_port_in_use_exits_with_a_clear_error_and_starts_nothing(
        tmp_path: Path) -> None:
    """A second `up` on a busy port printed the console URL as if all was well (the health
    check found the other stack's server), and its 3D view moved to the next port."""
    import socket

    for busy in ("console", "3D view"):
        port, viser = free_port(), free_port()
        with socket.socket() as holder:
            holder.bind(("127.0.0.1", port if busy == "console" else viser))
            holder.listen()
            out = subprocess.run(
                [sys.executable, "-m", "robocopilot.cli", "up", "--data-dir",
                 str(tmp_path / busy), "--port", str(port), "--viser-port", str(viser),
                 "--exit-after", "30"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stdout + out.stderr
        assert f"the {busy}'s port" in out.stderr and "in use" in out.stderr, out.stderr
        assert "console:" not in out.stdout
        assert not (tmp_path / busy).exists()  # nothing started, not even the database


def test_a_3d_view_whose_port_is_taken_refuses_to_move(tmp_path: Path) -> None:
    import socket

    from control.operators.inputs import InputBus
    from control.view.viser import PortTaken, RobotView

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        try:
            RobotView(InputBus(), port=taken)
        except PortTaken as exc:
            assert str(taken) in str(exc) and "--viser" in str(exc)
        else:
            raise AssertionError("the view moved to another port")


def test_an_autopilot_of_camera_policies_without_cameras_is_refused_and_starts_nothing(
        tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "up", "--autopilot", "--obs", "cameras",
         "--no-cameras", "--data-dir", str(tmp_path / "data"), "--port", str(free_port()),
         "--viser-port", str(free_port()), "--exit-after", "30"],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "--obs cameras" in out.stderr and "--no-cameras" in out.stderr, out.stderr
    assert not (tmp_path / "data").exists()


def test_up_off_loopback_in_clear_text_is_refused_and_starts_nothing(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "up", "--host", "0.0.0.0", "--data-dir",
         str(tmp_path / "data"), "--port", str(free_port()), "--viser-port", str(free_port()),
         "--exit-after", "30"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "clear text" in out.stderr and "--insecure" in out.stderr, out.stderr
    assert not (tmp_path / "data").exists()


def test_ups_server_believes_the_proxies_up_was_told_to_trust(tmp_path: Path) -> None:
    """``up --trusted-proxy`` reaches the server it starts, as ``server --trusted-proxy``
    (whose effect on the limiter test_server_tls.py checks on a real process)."""
    from robocopilot.cli import build_parser
    from robocopilot.up import server_args
    from server.settings import Settings

    up = build_parser().parse_args(["up", "--host", "0.0.0.0", "--insecure",
                                    "--trusted-proxy", "10.0.0.5",
                                    "--trusted-proxy", "10.0.0.6"])
    settings = Settings(data_dir=tmp_path, host=up.host,
                        forwarded_allow_ips=up.trusted_proxy)
    server = build_parser().parse_args(["server", *server_args(settings, up.insecure)])
    assert (server.host, server.insecure, server.trusted_proxy) == (
        "0.0.0.0", True, ["10.0.0.5", "10.0.0.6"])
    plain = build_parser().parse_args(["server", *server_args(Settings(data_dir=tmp_path),
                                                              False)])
    assert plain.trusted_proxy is None and not plain.insecure


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl for a test cert")
def test_up_serves_the_console_over_tls_and_its_processes_connect_through_it(
        tmp_path: Path) -> None:
    cert, key = self_signed_cert(tmp_path)
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "up", "--data-dir", str(tmp_path / "data"),
         "--port", str(port), "--viser-port", str(free_port()), "--tls-cert", str(cert),
         "--tls-key", str(key), "--exit-after", "300"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    assert proc.stdout is not None
    lines: list[str] = []
    try:
        token = None
        while token is None:
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
            if m := re.search(r"operator token \(shown once\): (\S+)", line):
                token = m.group(1)
        assert any(f"console:  https://127.0.0.1:{port}/" in x for x in lines), lines
        stream = proc.stdout
        threading.Thread(target=lambda: lines.extend(stream), daemon=True).start()
        trust = ssl.create_default_context(cafile=str(cert))
        api = httpx.Client(base_url=f"https://127.0.0.1:{port}/api/v1", verify=trust,
                           headers={"Authorization": f"Bearer {token}"}, timeout=10)
        # The control process and the worker reach the server only over HTTPS: the robot
        # registering is the control process's link through TLS.
        wait_while_moving(lambda: bool(api.get("/robots").json()), lambda: len(lines),
                          "the robot to register over TLS")
        assert api.get("/robots").json()[0]["name"] == "sim-1"
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=5).raise_for_status()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)


def test_the_server_is_stopped_after_the_processes_that_talk_to_it(tmp_path: Path) -> None:
    """Ctrl-C: the control process drains its last uploads and the worker reports its
    job's end to the server, so the server gets its signal only once they have exited."""
    import io

    from robocopilot.up import Child, Supervisor

    log = tmp_path / "order.log"
    # Each child writes when it is told to stop and, the client, when it has let go (after
    # a moment's work: with both signalled at once the server's line would come first).
    script = ("import signal, sys, time\n"
              "name, work = sys.argv[1], float(sys.argv[2])\n"
              "def bye(*_):\n"
              "    open(sys.argv[3], 'a').write(f'{name} told\\n')\n"
              "    time.sleep(work)\n"
              "    open(sys.argv[3], 'a').write(f'{name} gone\\n')\n"
              "    sys.exit(0)\n"
              "signal.signal(signal.SIGINT, bye)\n"
              "open(sys.argv[3], 'a').write(f'{name} up\\n')\n"
              "while True: time.sleep(0.05)\n")
    sup = Supervisor(io.StringIO())
    env = dict(os.environ)
    sup.add(Child("server", [sys.executable, "-c", script, "server", "0", str(log)], env,
                  stops_last=True))
    for name in ("control", "worker"):
        sup.add(Child(name, [sys.executable, "-c", script, name, "0.5", str(log)], env))
    deadline = time.monotonic() + 60
    while not (log.is_file() and log.read_text().count(" up") == 3):
        assert time.monotonic() < deadline, "the children did not start"
        time.sleep(0.05)
    sup.stop(grace=30)
    lines = log.read_text().splitlines()
    told = lines.index("server told")
    assert lines.index("control gone") < told and lines.index("worker gone") < told, lines
    assert lines[-1] == "server gone"
