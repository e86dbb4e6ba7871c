"""Server throughput on real uvicorn servers, SQLite and PostgreSQL side by side.

Budget (DESIGN.md §10): many console clients and a busy robot at once without the robot ever
waiting. Measured per database, each on its own uvicorn process on loopback:

- API latency p50/p99 at 1, 16 and 64 concurrent clients for a read route (a session's
  statistics, as the console polls it, on a session of 100 episodes) and a write route (a
  robot heartbeat); baseline in the same run: `GET /api/v1/health` at the same concurrency
  (no token, no ORM; it runs one `SELECT 1`).
- Claims per second: M queued jobs, N concurrent workers claiming over HTTP until the queue
  is empty; every claim is checked against the database (no job claimed twice).
- Statistics for a session of 10 000 episodes (seeded by bulk insert): the HTTP endpoint
  (query, summaries, stopping rule, JSON) and the pure functions of server.statistics alone.
- Hostile bodies: the time to refuse a 50 MiB JSON body whose headers came and whose body
  did not (no token, an unknown one, a valid one over the JSON cap), and `/health`'s latency
  while four clients send 20 MiB unauthenticated bodies one after another, beside its
  latency with nothing else going on.

The load generator is asyncio + httpx in this process, bounded in request count and time
per measurement; it shares the machine's cores with the server it measures.

Usage: python benchmarks/server.py [--quick] [--db sqlite --db postgresql]
       [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import asyncio
import glob
import json
import os
import platform
import pwd
import shutil
import socket
import sqlite3
import statistics as pystats
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.table import Table
from sqlalchemy import func, insert, select

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from server import manage, statistics  # noqa: E402
from server.db import make_engine, session_factory  # noqa: E402
from server.models import (  # noqa: E402
    Artifact,
    Episode,
    JobStatus,
    Role,
    Round,
    TeachingSession,
    TrainingJob,
    new_id,
    utcnow,
)
from server.settings import Settings  # noqa: E402

API = "/api/v1"
CONCURRENCY = (1, 16, 64)
PG_USER = "postgres"  # initdb refuses root


@dataclass(frozen=True)
class Sizes:
    requests: int  # per (route, concurrency), at most
    seconds: float  # per (route, concurrency), at most
    read_episodes: int  # in the session whose statistics the read route serves
    jobs: int
    workers: int
    stats_episodes: int
    stats_rounds: int
    repeats: int


FULL = Sizes(requests=2000, seconds=4.0, read_episodes=100, jobs=1000, workers=16,
             stats_episodes=10_000, stats_rounds=10, repeats=7)
QUICK = Sizes(requests=64, seconds=0.25, read_episodes=20, jobs=40, workers=4,
              stats_episodes=300, stats_rounds=5, repeats=2)


# ---------------------------------------------------------------------------------------
# Servers


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _pg_bin(name: str) -> str:
    found = shutil.which(name) or next(
        iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), reverse=True)), None)
    if found is None:
        raise RuntimeError(f"PostgreSQL's {name} not found on PATH or in "
                           "/usr/lib/postgresql/*/bin")
    return found


def _as_pg_user(cmd: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return cmd
    pwd.getpwnam(PG_USER)  # KeyError: no account to run the cluster as
    return ["runuser", "-u", PG_USER, "--", *cmd]


@contextmanager
def postgres_cluster() -> Iterator[tuple[str, str]]:
    """(URL of a fresh database, server version) on a throw-away loopback cluster."""
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    root = Path(tempfile.mkdtemp(prefix="robocopilot-bench-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, PG_USER)
    data, port = root / "data", free_port()
    subprocess.run(_as_pg_user([initdb, "-D", str(data), "-U", "postgres", "-A", "trust",
                                "-E", "UTF8", "--no-sync"]), check=True, capture_output=True)
    # Durability off as in the tests: this measures the server, not the disk's fsync.
    options = (f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off "
               "-c synchronous_commit=off -c full_page_writes=off -c max_connections=300")
    subprocess.run(_as_pg_user([pg_ctl, "-D", str(data), "-o", options, "-l",
                                str(root / "log"), "-w", "-t", "60", "start"]),
                   check=True, capture_output=True)
    try:
        import psycopg

        name = f"bench_{uuid.uuid4().hex[:8]}"
        with psycopg.connect(f"postgresql://postgres@127.0.0.1:{port}/postgres",
                             autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
            row = conn.execute("SHOW server_version").fetchone()
        version = str(row[0]) if row else "?"
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/{name}", version
    finally:
        subprocess.run(_as_pg_user([pg_ctl, "-D", str(data), "-m", "immediate", "stop"]),
                       capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


@contextmanager
def uvicorn_server(settings: Settings, on_start: Callable[[int], None] | None = None,
                   root: Path = ROOT, loop: str = "auto", http: str = "auto",
                   workers: int = 1) -> Iterator[str]:
    """A real uvicorn process serving create_app(settings) on loopback; yields its base URL.
    ``on_start``: told the process id (whose CPU time a benchmark reads; with ``workers``
    > 1 it is their supervisor's, and the workers are its children). ``root``: the
    checkout whose server it runs (another one, to compare with this one). ``loop`` and
    ``http``: uvicorn's event loop and HTTP parser ("auto": uvloop and httptools where they
    are installed, as `robocopilot server` runs). ``workers``: processes behind the one
    address, as `robocopilot server --processes` runs them (PostgreSQL, relaying events)."""
    port = free_port()
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(settings.data_dir),
           "ROBOCOPILOT_DATABASE_URL": settings.sqlalchemy_url,
           "ROBOCOPILOT_RELAY_EVENTS": str(settings.relay_events).lower(),
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "server.app:create_app", "--factory",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
         "--no-access-log", "--timeout-keep-alive", "120", "--loop", loop, "--http", http,
         "--limit-concurrency", str(settings.max_concurrency),
         *(["--workers", str(workers)] if workers > 1 else [])], cwd=root, env=env)
    if on_start is not None:
        on_start(proc.pid)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"uvicorn exited with {proc.returncode}")
            try:
                if httpx.get(base + API + "/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not answer within 30 s")
            time.sleep(0.05)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------------------------------
# Seeding (straight into the database, bulk)


def seed_session(settings: Settings, episodes: int, rounds: int) -> str:
    """A teaching session with `rounds` DAgger rounds and `episodes` episodes over them."""
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with session_factory(engine)() as session:
            sid = new_id()
            session.add(TeachingSession(id=sid, name=f"bench {episodes}", task="pick",
                                        settings={}, stopping_rule={}, created_by="bench"))
            round_ids = [new_id() for _ in range(rounds)]
            session.flush()
            session.execute(insert(Round), [
                {"id": r, "session_id": sid, "index": i, "kind": "dagger",
                 "status": "closed"} for i, r in enumerate(round_ids)])
            sha = "0" * 64
            if session.get(Artifact, sha) is None:
                session.add(Artifact(sha256=sha, size=1))
                session.flush()
            now = utcnow()
            rows = []
            for i in range(episodes):
                human = (i * 37) % 120
                segments = [[10 * k, 10 * k + 5] for k in range(i % 4)]
                rows.append({
                    "id": str(uuid.uuid4()), "session_id": sid,
                    "round_id": round_ids[i * rounds // episodes], "artifact_sha256": sha,
                    "content_hash": f"{i:064x}", "size_bytes": 1 << 20, "task": "pick",
                    "operator": "bench", "seed": i, "num_steps": 300,
                    "num_human_steps": human, "interventions": segments,
                    "duration_s": 10.0, "success": None if i % 10 == 0 else i % 3 != 0,
                    "subtasks": {"grasp": i % 2 == 0, "place": i % 5 != 0},
                    "discarded": i % 50 == 0, "notes": "", "partial": False,
                    "recorded_at": now + timedelta(seconds=i)})
            for start in range(0, len(rows), 2000):
                session.execute(insert(Episode), rows[start:start + 2000])
            session.commit()
            return sid
    finally:
        engine.dispose()


def seed_jobs(settings: Settings, count: int) -> list[str]:
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with session_factory(engine)() as session:
            ids = [new_id() for _ in range(count)]
            session.execute(insert(TrainingJob), [
                {"id": j, "kind": "finetune", "created_by": "bench", "params": {},
                 "priority": 0} for j in ids])
            session.commit()
            return ids
    finally:
        engine.dispose()


def pure_statistics_seconds(settings: Settings, session_id: str, repeats: int
                            ) -> tuple[float, float]:
    """(median seconds of server.statistics on the session's summaries, of loading them)."""
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with session_factory(engine)() as session:
            round_ids = list(session.scalars(select(Round.id).where(
                Round.session_id == session_id).order_by(Round.index)))
            columns = (Episode.round_id, Episode.num_steps, Episode.num_human_steps,
                       Episode.interventions, Episode.success, Episode.subtasks,
                       Episode.discarded)
            loads, times = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                summaries = [
                    statistics.EpisodeSummary(round_id=r, num_steps=n, num_human_steps=h,
                                              num_interventions=len(segs), success=ok,
                                              subtasks=sub, discarded=disc)
                    for r, n, h, segs, ok, sub, disc in session.execute(
                        select(*columns).where(Episode.session_id == session_id))]
                t1 = time.perf_counter()
                statistics.by_round(summaries, round_ids)
                statistics.summarize(summaries)
                times.append(time.perf_counter() - t1)
                loads.append(t1 - t0)
            return pystats.median(times), pystats.median(loads)
    finally:
        engine.dispose()


# ---------------------------------------------------------------------------------------
# Load generation


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


async def load(client: httpx.AsyncClient, send: Callable[[httpx.AsyncClient],
               Awaitable[httpx.Response]], concurrency: int, requests: int,
               seconds: float) -> dict[str, Any]:
    """`concurrency` clients send back to back until `requests` went out or time is up."""
    latencies: list[float] = []
    errors = 0
    issued = 0
    deadline = time.perf_counter() + seconds

    async def one_client() -> None:
        nonlocal issued, errors
        first = True  # every client is measured at least once, however slow the machine
        while first or (issued < requests and time.perf_counter() < deadline):
            first = False
            issued += 1
            t0 = time.perf_counter()
            try:
                response = await send(client)
            except httpx.TransportError:  # a dropped connection counts as an error
                errors += 1
                continue
            latencies.append(time.perf_counter() - t0)
            if response.status_code >= 400:
                errors += 1

    start = time.perf_counter()
    await asyncio.gather(*(one_client() for _ in range(concurrency)))
    wall = time.perf_counter() - start
    return {"concurrency": concurrency, "requests": len(latencies), "errors": errors,
            "p50_ms": 1000 * percentile(latencies, 50),
            "p99_ms": 1000 * percentile(latencies, 99),
            "rps": len(latencies) / wall}


async def measure_latency(base: str, routes: dict[str, Callable[[httpx.AsyncClient],
                          Awaitable[httpx.Response]]], sizes: Sizes
                          ) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in routes}
    for concurrency in CONCURRENCY:
        limits = httpx.Limits(max_connections=concurrency,
                              max_keepalive_connections=concurrency)
        async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60) as client:
            for name, send in routes.items():
                await send(client)  # warm the connection and the route
                out[name].append(await load(client, send, concurrency,
                                            max(sizes.requests, concurrency), sizes.seconds))
    return out


async def measure_claims(base: str, token: str, workers: int) -> dict[str, Any]:
    """Workers claim until the queue answers 204; returns what each one got. A run longer
    than the lease, without heartbeats, sees leases expire and their jobs claimed again:
    that is the queue working. A double claim is a claim made while another claim's lease
    on the same job was still live (the server's own timestamps)."""
    claimed: dict[str, list[str]] = {f"bench-worker-{i}": [] for i in range(workers)}
    leases: list[tuple[str, datetime, datetime]] = []  # job, claimed at, lease expiry
    errors = 0
    headers = {"Authorization": f"Bearer {token}"}

    deadline = time.perf_counter() + 120  # bounded even if the server keeps failing

    async def worker(client: httpx.AsyncClient, name: str) -> None:
        nonlocal errors
        while time.perf_counter() < deadline:
            try:
                response = await client.post(API + "/jobs/claim", json={"worker": name},
                                             headers=headers)
            except httpx.TransportError:
                errors += 1
                continue
            if response.status_code == 204:
                return
            if response.status_code != 200:
                errors += 1
                continue
            job = response.json()
            claimed[name].append(job["id"])
            leases.append((job["id"], datetime.fromisoformat(job["heartbeat_at"]),
                           datetime.fromisoformat(job["lease_expires_at"])))

    limits = httpx.Limits(max_connections=workers, max_keepalive_connections=workers)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60) as client:
        start = time.perf_counter()
        await asyncio.gather(*(worker(client, name) for name in claimed))
        wall = time.perf_counter() - start
    ids = [j for got in claimed.values() for j in got]
    live_until: dict[str, datetime] = {}
    double = 0
    for job_id, at, expires in sorted(leases, key=lambda lease: lease[1]):
        if job_id in live_until and at < live_until[job_id]:
            double += 1
        live_until[job_id] = expires
    return {"workers": workers, "claimed": len(ids), "errors": errors, "seconds": wall,
            "claims_per_s": len(ids) / wall, "double_claims": double,
            "reclaimed_after_expiry": len(ids) - len(set(ids)) - double,
            "by_worker": claimed}


def check_claims(settings: Settings, job_ids: list[str], by_worker: dict[str, list[str]]
                 ) -> dict[str, int]:
    """Every job is running, leased to exactly the worker that was told it got it last,
    on as many attempts as it was claimed."""
    claims = Counter(j for got in by_worker.values() for j in got)
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with session_factory(engine)() as session:
            rows = session.execute(select(TrainingJob.id, TrainingJob.status,
                                          TrainingJob.worker, TrainingJob.attempts)
                                   .where(TrainingJob.id.in_(job_ids))).all()
            running = session.scalar(select(func.count()).select_from(TrainingJob).where(
                TrainingJob.status == JobStatus.RUNNING))
    finally:
        engine.dispose()
    # A lease that expired may have gone to another worker: the row names one claimant.
    claimants: dict[str, set[str]] = {}
    for w, got in by_worker.items():
        for j in got:
            claimants.setdefault(j, set()).add(w)
    mismatched = sum(1 for j, status, w, attempts in rows
                     if status != JobStatus.RUNNING or attempts != claims[j]
                     or w not in claimants.get(j, ()))
    return {"unclaimed_or_mismatched": mismatched, "running": int(running or 0)}


def _refusal_ms(base: str, path: str, declared: int, token: str | None) -> tuple[int, float]:
    """A POST declaring ``declared`` bytes of JSON, headers only: the status the server
    answers before a byte of the body is sent, and how long that took."""
    host, port = base.removeprefix("http://").split(":")
    head = (f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {declared}\r\n"
            + (f"Authorization: Bearer {token}\r\n" if token else "") + "\r\n").encode()
    with socket.create_connection((host, int(port)), timeout=60) as sock:
        t0 = time.perf_counter()
        sock.sendall(head)
        status_line = sock.makefile("rb").readline()
        took = time.perf_counter() - t0
    return int(status_line.split()[1]), 1000 * took


def _flood(base: str, declared: int, stop: threading.Event, sent: list[int]) -> None:
    """Unauthenticated bodies of ``declared`` bytes, one connection after another, each
    sent as fast as the server takes it until the server answers or closes."""
    host, port = base.removeprefix("http://").split(":")
    head = (f"POST {API}/jobs HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json"
            f"\r\nContent-Length: {declared}\r\n\r\n").encode()
    chunk = b" " * 65536
    while not stop.is_set():
        try:
            with socket.create_connection((host, int(port)), timeout=5) as sock:
                sock.sendall(head)
                for _ in range(declared // len(chunk)):
                    if stop.is_set():
                        break
                    sock.sendall(chunk)
                    sent[0] += len(chunk)
        except OSError:
            pass  # refused or closed by the server: what it should do; go again


def measure_hostile_bodies(base: str, tokens: dict[Role, str], sizes: Sizes
                           ) -> dict[str, Any]:
    """What an unauthenticated 50 MiB body costs: the refusal's time, with and without a
    token; and health's latency while four clients flood the server with 20 MiB bodies,
    beside health's latency with no flood (the baseline, in the same run)."""
    refusals = []
    for case, token in (("no token", None), ("unknown token", "rcp_not-a-token"),
                        ("operator token", tokens[Role.OPERATOR])):
        status, ms = _refusal_ms(base, API + "/jobs", 50 << 20, token)
        refusals.append({"case": case, "declared_mib": 50, "status": status, "ms": ms})

    def health_latencies() -> list[float]:
        times = []
        with httpx.Client(base_url=base, timeout=60) as client:
            client.get(API + "/health")
            for _ in range(max(20, sizes.requests // 20)):
                t0 = time.perf_counter()
                client.get(API + "/health").raise_for_status()
                times.append(1000 * (time.perf_counter() - t0))
        return times

    quiet = health_latencies()
    stop, sent = threading.Event(), [0]
    flooders = [threading.Thread(target=_flood, args=(base, 20 << 20, stop, sent),
                                 daemon=True) for _ in range(4)]
    for t in flooders:
        t.start()
    try:
        time.sleep(0.2)
        flooded = health_latencies()
    finally:
        stop.set()
        for t in flooders:
            t.join(timeout=10)
    return {"refusals": refusals,
            "health": [{"while": "nothing else", "p50_ms": percentile(quiet, 50),
                        "p99_ms": percentile(quiet, 99), "max_ms": max(quiet)},
                       {"while": "4 clients flood 20 MiB bodies",
                        "p50_ms": percentile(flooded, 50), "p99_ms": percentile(flooded, 99),
                        "max_ms": max(flooded), "flood_mib_sent": sent[0] / 2**20}]}


async def measure_statistics_endpoint(base: str, token: str, session_id: str, repeats: int
                                      ) -> list[float]:
    async with httpx.AsyncClient(base_url=base, timeout=120) as client:
        times = []
        for _ in range(repeats + 1):  # the first one warms caches and is dropped
            t0 = time.perf_counter()
            response = await client.get(f"{API}/sessions/{session_id}/statistics",
                                        headers={"Authorization": f"Bearer {token}"})
            times.append(time.perf_counter() - t0)
            response.raise_for_status()
        return times[1:]


# ---------------------------------------------------------------------------------------
# One database, end to end


def run_database(kind: str, url: str, data_dir: Path, sizes: Sizes) -> dict[str, Any]:
    settings = Settings(data_dir=data_dir, database_url=url)
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"bench-{role.value}",
                                        operator=f"bench-{role.value}")
              for role in (Role.VIEWER, Role.CONTROL, Role.WORKER, Role.OPERATOR)}
    read_session = seed_session(settings, sizes.read_episodes, 2)
    t0 = time.perf_counter()
    big_session = seed_session(settings, sizes.stats_episodes, sizes.stats_rounds)
    seed_seconds = time.perf_counter() - t0
    job_ids = seed_jobs(settings, sizes.jobs)
    result: dict[str, Any] = {"database": kind}
    with uvicorn_server(settings) as base:
        robot = httpx.post(base + API + "/robots", json={"name": "bench-robot",
                                                         "backend": "sim"},
                           headers={"Authorization": f"Bearer {tokens[Role.CONTROL]}"})
        robot.raise_for_status()
        robot_id = robot.json()["id"]
        viewer = {"Authorization": f"Bearer {tokens[Role.VIEWER]}"}
        control = {"Authorization": f"Bearer {tokens[Role.CONTROL]}"}
        state = {"mode": "policy", "in_control": "policy", "loop_hz": 499.7, "alerts": []}

        def health(c: httpx.AsyncClient) -> Awaitable[httpx.Response]:
            return c.get(API + "/health")

        def read(c: httpx.AsyncClient) -> Awaitable[httpx.Response]:
            return c.get(f"{API}/sessions/{read_session}/statistics", headers=viewer)

        def write(c: httpx.AsyncClient) -> Awaitable[httpx.Response]:
            return c.post(f"{API}/robots/{robot_id}/heartbeat", json=state, headers=control)

        result["latency"] = asyncio.run(measure_latency(base, {
            "health": health, "statistics": read, "heartbeat": write}, sizes))
        claims = asyncio.run(measure_claims(base, tokens[Role.WORKER], sizes.workers))
        claims.update(check_claims(settings, job_ids, claims.pop("by_worker")))
        claims["jobs"] = sizes.jobs
        result["claims"] = claims
        endpoint = asyncio.run(measure_statistics_endpoint(
            base, tokens[Role.VIEWER], big_session, sizes.repeats))
        result["hostile_bodies"] = measure_hostile_bodies(base, tokens, sizes)
    pure, loading = pure_statistics_seconds(settings, big_session, sizes.repeats)
    result["statistics"] = {
        "episodes": sizes.stats_episodes, "rounds": sizes.stats_rounds,
        "seed_seconds": seed_seconds,
        "endpoint_ms_median": 1000 * pystats.median(endpoint),
        "endpoint_ms_min": 1000 * min(endpoint),
        "load_rows_ms_median": 1000 * loading,
        "pure_ms_median": 1000 * pure}
    return result


@contextmanager
def database(kind: str, root: Path) -> Iterator[tuple[str, str]]:
    if kind == "sqlite":
        yield f"sqlite:///{root / 'robocopilot.db'}", sqlite3.sqlite_version
    elif kind == "postgresql":
        with postgres_cluster() as found:
            yield found
    else:
        raise ValueError(f"unknown database {kind!r}")


def machine() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu": cpu,
            "cores": os.cpu_count(), "python": platform.python_version(),
            "httpx": httpx.__version__,
            "uvicorn": __import__("uvicorn").__version__}


def run(sizes: Sizes, databases: list[str]) -> dict[str, Any]:
    results: dict[str, Any] = {"machine": machine(), "quick": sizes == QUICK,
                               "sizes": sizes.__dict__, "databases": {}}
    for kind in databases:
        with (tempfile.TemporaryDirectory(prefix=f"robocopilot-bench-{kind}-") as tmp,
              database(kind, Path(tmp)) as (url, version)):
            one = run_database(kind, url, Path(tmp) / "data", sizes)
            one["version"] = version
            results["databases"][kind] = one
    return results


def print_tables(results: dict[str, Any], console: Console) -> None:
    table = Table(title="API latency (uvicorn, one process, loopback): health = baseline "
                  "(SELECT 1), statistics = GET a session's statistics (read), heartbeat = "
                  "POST a robot heartbeat (write)")
    for col in ("database", "route", "clients", "requests", "p50 ms", "p99 ms", "req/s",
                "errors"):
        table.add_column(col, justify="left" if col in ("database", "route") else "right")
    for kind, one in results["databases"].items():
        for route, rows in one["latency"].items():
            for row in rows:
                table.add_row(kind, route, str(row["concurrency"]), str(row["requests"]),
                              f"{row['p50_ms']:.2f}", f"{row['p99_ms']:.2f}",
                              f"{row['rps']:.0f}", str(row["errors"]))
    console.print(table)
    queue = Table(title="Job queue: concurrent claims over HTTP")
    for col in ("database", "jobs", "workers", "claimed", "claims/s", "double claims",
                "claimed again after expiry", "mismatched", "errors"):
        queue.add_column(col, justify="left" if col == "database" else "right")
    for kind, one in results["databases"].items():
        c = one["claims"]
        queue.add_row(kind, str(c["jobs"]), str(c["workers"]), str(c["claimed"]),
                      f"{c['claims_per_s']:.0f}", str(c["double_claims"]),
                      str(c["reclaimed_after_expiry"]), str(c["unclaimed_or_mismatched"]),
                      str(c["errors"]))
    console.print(queue)
    hostile = Table(title="Hostile bodies: a 50 MiB JSON body declared, headers sent, body "
                    "not; /health beside four clients flooding 20 MiB unauthenticated bodies "
                    "(baseline: /health alone)")
    for col in ("database", "case", "answer", "ms", "p50 ms", "p99 ms", "max ms"):
        hostile.add_column(col, justify="left" if col in ("database", "case") else "right")
    for kind, one in results["databases"].items():
        h = one["hostile_bodies"]
        for r in h["refusals"]:
            hostile.add_row(kind, f"POST /jobs, {r['case']}", str(r["status"]),
                            f"{r['ms']:.1f}", "", "", "")
        for r in h["health"]:
            hostile.add_row(kind, f"GET /health while {r['while']}", "200", "",
                            f"{r['p50_ms']:.2f}", f"{r['p99_ms']:.2f}", f"{r['max_ms']:.1f}")
    console.print(hostile)
    stats = Table(title="Statistics of one session")
    for col in ("database", "episodes", "rounds", "endpoint median ms", "endpoint min ms",
                "load rows ms", "pure functions ms"):
        stats.add_column(col, justify="left" if col == "database" else "right")
    for kind, one in results["databases"].items():
        s = one["statistics"]
        stats.add_row(kind, str(s["episodes"]), str(s["rounds"]),
                      f"{s['endpoint_ms_median']:.1f}", f"{s['endpoint_ms_min']:.1f}",
                      f"{s['load_rows_ms_median']:.1f}", f"{s['pure_ms_median']:.1f}")
    console.print(stats)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="tiny counts: a smoke run")
    parser.add_argument("--db", action="append", choices=["sqlite", "postgresql"],
                        help="database(s) to measure (default: both)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    results = run(QUICK if args.quick else FULL, args.db or ["sqlite", "postgresql"])
    print_tables(results, Console(width=max(100, Console().width)))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "server.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
