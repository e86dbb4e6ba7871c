"""Two server processes on one PostgreSQL, as behind one address: an event published by
one reaches a console whose stream the other holds, and an operator's command given to
one reaches the robot polling the other at once (server.relay, LISTEN/NOTIFY)."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from pathlib import Path

import httpx
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from services import free_port, new_pg_database

from server import manage
from server.models import Role
from server.relay import LAGGED, MAX_PAYLOAD, conninfo, decode, encode
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
STATE = {"mode": "policy", "in_control": "policy", "loop_hz": 500.0, "alerts": []}


def _until(check: Callable[[], bool], what: str, limit: float = 180.0) -> None:
    """A hang guard, not a speed check."""
    deadline = time.monotonic() + limit
    while not check():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.05)


def command_delivered(issue: Callable[[], httpx.Response],
                      poll: Callable[[], httpx.Response], what: str) -> str:
    """An operator's take-over issued one way, polled for another way until it comes,
    exactly once; its id."""
    issued = issue()
    assert issued.status_code == 201, issued.text
    taken: list[dict] = []

    def delivered() -> bool:
        taken.extend(poll().json())
        return bool(taken)

    _until(delivered, what)
    assert [t["id"] for t in taken] == [issued.json()["id"]]
    return str(issued.json()["id"])


@contextmanager
def server_process(settings: Settings, **extra: str) -> Iterator[str]:
    port = free_port()
    env = {**os.environ, **extra, "ROBOCOPILOT_DATA_DIR": str(settings.data_dir),
           "ROBOCOPILOT_DATABASE_URL": settings.sqlalchemy_url,
           "ROBOCOPILOT_RELAY_EVENTS": "true",
           # A poll answers "none" from memory for an hour: only the relay brings news.
           "ROBOCOPILOT_COMMAND_RECHECK_SECONDS": "3600"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "server.app:create_app", "--factory", "--host",
         "127.0.0.1", "--port", str(port), "--log-level", "warning", "--no-access-log"],
        cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}/api/v1"

    def up() -> bool:
        assert proc.poll() is None, "the server process exited"
        try:
            return httpx.get(f"{url}/health", timeout=5).status_code == 200
        except httpx.TransportError:
            return False

    try:
        _until(up, "the server process answering")
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


class Viewer:
    """A console's event stream on one server, read by a thread of its own."""

    def __init__(self, url: str, token: str) -> None:
        self.events: list[tuple[str, dict]] = []
        self.open = threading.Event()
        self.port: int | None = None  # the stream's connection, this side
        self._client = httpx.Client(timeout=httpx.Timeout(30, read=None))
        self._thread = threading.Thread(target=self._read, args=(url, token), daemon=True)
        self._thread.start()

    def _read(self, url: str, token: str) -> None:
        kind = ""
        try:
            with self._client.stream("GET", f"{url}/events", params={"token": token}) as r:
                self.port = client_port(r)
                for line in r.iter_lines():
                    self.open.set()
                    if line.startswith("event:"):
                        kind = line[6:].strip()
                    elif line.startswith("data:"):
                        self.events.append((kind, json.loads(line[5:])))
        except httpx.HTTPError:
            pass  # closed at the end of the test

    def close(self) -> None:
        self._client.close()


def test_events_and_commands_cross_between_two_server_processes(
        pg_server: str, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", database_url=new_pg_database(pg_server))
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"scale-{role.value}",
                                        operator=f"{role.value}-person") for role in Role}
    auth = {role: {"Authorization": f"Bearer {t}"} for role, t in tokens.items()}
    with ExitStack() as stack:
        a = stack.enter_context(server_process(settings))
        b = stack.enter_context(server_process(settings))
        viewer = Viewer(b, tokens[Role.VIEWER])
        stack.callback(viewer.close)
        _until(viewer.open.is_set, "the viewer's stream open")
        robot = httpx.post(f"{a}/robots", headers=auth[Role.CONTROL],
                           json={"name": "fleet-1", "backend": "sim", "task": "pick"}).json()

        # The robot reports to A; B's viewer sees it (reported again until B listens, as a
        # robot does ten times a second).
        def seen_on_b() -> bool:
            answer = httpx.post(f"{a}/robots/{robot['id']}/heartbeat",
                                headers=auth[Role.CONTROL], json={**STATE, "alerts": ["via a"]})
            assert answer.status_code == 200, answer.text
            return any(kind == "robot" and e["id"] == robot["id"]
                       and e["state"]["alerts"] == ["via a"] for kind, e in viewer.events)

        _until(seen_on_b, "A's robot event on B's stream")

        # The robot polls A, which has looked and found nothing; the operator commands it
        # through B. Without the relay, A would answer "none" for an hour.
        poll = f"{a}/robots/{robot['id']}/commands/next"
        assert httpx.post(poll, headers=auth[Role.CONTROL]).json() == []
        issued = command_delivered(
            lambda: httpx.post(f"{b}/robots/{robot['id']}/commands",
                               headers=auth[Role.OPERATOR],
                               json={"kind": "take_over", "payload": {}}),
            lambda: httpx.post(poll, headers=auth[Role.CONTROL]), "B's command delivered by A")
        # B's own viewer sees the command too (published in B), once.
        _until(lambda: any(k == "command" for k, _ in viewer.events), "B's command event")
        assert [e["id"] for k, e in viewer.events if k == "command"] == [issued]


def client_port(response: httpx.Response) -> int:
    """The local port of the connection a response came on."""
    return int(response.extensions["network_stream"].get_extra_info("client_addr")[1])


def workers_of(pid: int) -> list[int]:
    """The uvicorn worker processes a server process has started (spawned children: not
    multiprocessing's resource tracker beside them)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            spawned = b"spawn_main" in (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue  # gone meanwhile
        if int(fields[1]) == pid and spawned:
            found.append(int(stat.parent.name))
    return found


def holder(pids: list[int], server_port: int, client: int) -> int | None:
    """Which of ``pids`` holds the server's end of the connection from local port
    ``client`` (from /proc: the socket's inode in /proc/net/tcp, and the process whose
    file descriptors include it)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, remote = (int(a.rsplit(":", 1)[1], 16) for a in fields[1:3])
            if (local, remote) == (server_port, client):
                inodes.add(f"socket:[{fields[9]}]")
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                if os.readlink(fd) in inodes:
                    return pid
            except OSError:
                continue
    return None


def test_one_address_served_by_two_processes_is_one_server_to_viewers_and_robots(
        pg_server: str, tmp_path: Path) -> None:
    """`robocopilot server --processes 2`: the kernel hands each connection to one of two
    worker processes. Viewers held by either see a robot report taken by one, and an
    operator's command taken by one reaches the robot whose polls the other answers."""
    settings = Settings(data_dir=tmp_path / "data", database_url=new_pg_database(pg_server))
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"one-{role.value}",
                                        operator=f"{role.value}-person") for role in Role}
    auth = {role: {"Authorization": f"Bearer {t}"} for role, t in tokens.items()}
    port = free_port()
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(settings.data_dir),
           "ROBOCOPILOT_DATABASE_URL": settings.sqlalchemy_url,
           # A poll answers "none" from memory for an hour: only the relay brings news.
           "ROBOCOPILOT_COMMAND_RECHECK_SECONDS": "3600"}
    proc = subprocess.Popen([sys.executable, "-m", "robocopilot.cli", "server", "--port",
                             str(port), "--processes", "2", "--no-access-log"],
                            cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}/api/v1"
    with ExitStack() as stack:
        stack.callback(lambda: (proc.terminate(), proc.wait(timeout=60)))

        def up() -> bool:
            assert proc.poll() is None, "the server exited"
            try:
                return (len(workers_of(proc.pid)) >= 2
                        and httpx.get(f"{url}/health", timeout=5).status_code == 200)
            except httpx.TransportError:
                return False

        _until(up, "two worker processes answering")
        workers = workers_of(proc.pid)
        assert len(workers) == 2, workers

        def stream_holder(viewer: Viewer) -> int | None:
            return None if viewer.port is None else holder(workers, port, viewer.port)

        # Viewers until both workers hold some (each connection goes to one of them).
        viewers: dict[int, list[Viewer]] = {}
        while len(viewers) < 2:
            assert sum(map(len, viewers.values())) < 40, "every stream went to one process"
            viewer = Viewer(url, tokens[Role.VIEWER])
            stack.callback(viewer.close)
            _until(functools.partial(stream_holder, viewer), "the viewer's stream held")
            viewers.setdefault(stream_holder(viewer) or 0, []).append(viewer)

        def client_held_by(want: int | None) -> tuple[httpx.Client, int]:
            """A keep-alive client whose connection the process ``want`` (any: None)
            holds. Which process accepts a connection is the kernel's choice: they are
            opened in bursts, side by side, until one lands where it is wanted."""
            for _ in range(20):
                clients = [httpx.Client(base_url=url, timeout=30) for _ in range(8)]
                with ThreadPoolExecutor(len(clients)) as pool:
                    ports = list(pool.map(lambda c: client_port(c.get("/health")), clients))
                found = [(c, holder(workers, port, p)) for c, p in zip(clients, ports,
                                                                      strict=True)]
                pick = next(((c, h) for c, h in found
                             if h is not None and want in (None, h)), None)
                for c, _ in found:
                    if pick is None or c is not pick[0]:
                        c.close()
                if pick is not None:
                    stack.callback(pick[0].close)
                    return pick[0], pick[1]  # type: ignore[return-value]
            raise AssertionError(f"no connection held by {want}")

        robot_http, robot_side = client_held_by(None)
        other = next(w for w in workers if w != robot_side)
        operator_http, _ = client_held_by(other)
        robot = robot_http.post("/robots", headers=auth[Role.CONTROL],
                                json={"name": "one-address", "backend": "sim",
                                      "task": "pick"}).json()
        poll = f"/robots/{robot['id']}/commands/next"
        everyone = [v for vs in viewers.values() for v in vs]

        def seen_by_all() -> bool:  # reported again until the relay listens, as a robot does
            answer = robot_http.post(poll, headers=auth[Role.CONTROL],
                                     json={**STATE, "alerts": ["one address"]})
            assert answer.status_code == 200 and answer.json() == [], answer.text
            return all(any(k == "robot" and e["state"]["alerts"] == ["one address"]
                           for k, e in v.events) for v in everyone)

        _until(seen_by_all, "the report on every viewer's stream, on both processes")
        command_delivered(
            lambda: operator_http.post(f"/robots/{robot['id']}/commands",
                                       headers=auth[Role.OPERATOR],
                                       json={"kind": "take_over", "payload": {}}),
            lambda: robot_http.post(poll, headers=auth[Role.CONTROL]),
            "the command taken by one process, delivered by the other")
        # Both were answered by the processes they were held by all along.
        assert holder(workers, port, client_port(robot_http.get("/health"))) == robot_side
        assert holder(workers, port, client_port(operator_http.get("/health"))) == other


def test_several_server_processes_need_postgresql(tmp_path: Path) -> None:
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "data")}
    env.pop("ROBOCOPILOT_DATABASE_URL", None)
    done = subprocess.run([sys.executable, "-m", "robocopilot.cli", "server", "--port",
                           str(free_port()), "--processes", "2"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert "--processes 2 needs PostgreSQL" in done.stderr
    assert not (tmp_path / "data").exists() or not any((tmp_path / "data").iterdir())


def test_settings_reach_another_process_as_they_were_given(tmp_path: Path) -> None:
    given = Settings(data_dir=tmp_path, forwarded_allow_ips=["10.0.0.1", "10.0.0.2"],
                     login_max_failures=7, token_cache_seconds=0.5, dev_mode=True)
    env = manage.environment(given)
    got = subprocess.run(
        [sys.executable, "-c", "from server.settings import Settings; "
                               "print(Settings().model_dump_json())"],
        cwd=ROOT, env={**{k: v for k, v in os.environ.items()
                          if not k.startswith("ROBOCOPILOT_")}, **env},
        capture_output=True, text=True, timeout=120)
    assert got.returncode == 0, got.stderr
    assert Settings.model_validate_json(got.stdout) == given


def test_unknown_tokens_count_against_an_address_in_every_server_process(
        pg_server: str, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", database_url=new_pg_database(pg_server))
    manage.db_upgrade(settings)
    control = manage.create_token(settings, Role.CONTROL, "scale-control")
    viewer_token = manage.create_token(settings, Role.VIEWER, "scale-viewer")
    bad = {"Authorization": "Bearer rcp_not-a-token"}
    limit = {"ROBOCOPILOT_LOGIN_MAX_FAILURES": "4"}
    with ExitStack() as stack:
        a = stack.enter_context(server_process(settings, **limit))
        b = stack.enter_context(server_process(settings, **limit))
        viewer = Viewer(b, viewer_token)
        stack.callback(viewer.close)
        _until(viewer.open.is_set, "the viewer's stream open")
        robot = httpx.post(f"{a}/robots", headers={"Authorization": f"Bearer {control}"},
                           json={"name": "fleet-2", "backend": "sim", "task": "pick"}).json()
        beat = 0

        def marker_seen_on_b() -> bool:
            # A's events reach B in the order A sent them: once B has seen this one, it has
            # heard every failure A counted before it.
            nonlocal beat
            beat += 1
            httpx.post(f"{a}/robots/{robot['id']}/heartbeat",
                       headers={"Authorization": f"Bearer {control}"},
                       json={**STATE, "alerts": [f"marker {beat}"]})
            return any(k == "robot" and e["state"]["alerts"] == [f"marker {beat}"]
                       for k, e in viewer.events)

        _until(marker_seen_on_b, "B hearing A")  # the relay is in force both ways now
        for _ in range(4):
            assert httpx.get(f"{a}/whoami", headers=bad).status_code == 401
        _until(marker_seen_on_b, "B hearing A's failures")
        # B has seen none of them itself, and locks the address out at its first try.
        refused = httpx.get(f"{b}/whoami", headers=bad)
        assert refused.status_code == 429, refused.text
        assert "Retry-After" in refused.headers
        # No viewer was told of an address.
        assert not any(k.startswith("_") for k, _ in viewer.events)


def test_relaying_events_needs_postgresql(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="relay_events needs PostgreSQL"):
        Settings(data_dir=tmp_path, relay_events=True)


@given(origin=st.text("0123456789abcdef", min_size=32, max_size=32),
       kind=st.sampled_from(["robot", "job", "episode", "command", "statistics"]),
       data=st.recursive(st.none() | st.booleans() | st.integers() | st.text(),
                         lambda inner: st.lists(inner) | st.dictionaries(st.text(), inner)))
def test_a_notification_carries_an_event_whole_or_says_lagged(
        origin: str, kind: str, data: object) -> None:
    text = json.dumps(data, separators=(",", ":"))
    got = decode(encode(origin, kind, text))
    if len(f"{origin} {kind} {text}".encode()) <= MAX_PAYLOAD:
        assert got == (origin, kind, text)
    else:  # too big for NOTIFY: the other processes' consoles read everything again
        assert got == (origin, "lagged", LAGGED)
    assert len(encode(origin, kind, text).encode()) <= MAX_PAYLOAD


def test_the_relay_connects_with_the_servers_own_url() -> None:
    assert conninfo("postgresql+psycopg://u:p%40ss@db:5433/rc") == "postgresql://u:p%40ss@db:5433/rc"
