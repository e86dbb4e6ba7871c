"""The server under a fleet's load, arriving at fixed rates (open loop), on SQLite and
PostgreSQL side by side.

A lab's fleet puts a steady load on the server whatever its answers: R robots each report
their state at 10 Hz and poll for commands at 10 Hz (the control process's link), 8
workers heartbeat their leases and try to claim a job at 1 Hz each, 8 console viewers hold
the event stream open, and every robot uploads an episode a minute. The rates are fixed:
a server that falls behind shows it as a rate achieved below the one offered and in the
latencies. The baseline, measured the same way right after, by the same processes:
`GET /api/v1/health` alone at the fleet's whole request rate.

The robots' links come from a compiled load tool, `hey` (Debian's package), one process per
robot and route: a robot's link sends one request at a time (control.link.server), so each
is a closed loop held to its rate, its latency counted from when it was sent. The workers,
the viewers and the uploads, a few dozen requests a second, come from this script's own
process, each request sent at its scheduled time whether or not the last was answered,
its latency counted from that time. Every generating process's CPU time is reported
beside the server's; they all share the machine's cores. Per route: the rate offered and
achieved, p50, p99 and the largest latency, errors; the server's CPU; and for the
viewers, how long a robot's state took from its report to their event stream.

Usage: python benchmarks/fleet.py [--robots 8 --robots 32 --robots 64] [--db sqlite]
       [--db postgresql] [--seconds 20] [--out benchmarks/results] [--before CHECKOUT]
       [--processes 1 --processes 2] [--link separate --link one-trip]
       [--uvicorn asyncio/h11 --uvicorn uvloop/httptools]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this folder comes first on the path, and its server.py would shadow the
# server package: the repository's root goes first instead.
sys.path[:] = [str(ROOT), *(p for p in sys.path
                            if Path(p or ".").resolve() not in (ROOT, ROOT / "benchmarks"))]

from benchmarks.server import database, machine, percentile, uvicorn_server  # noqa: E402
from contract.episode import EpisodeSchema, Labels, Mode, Source, pack  # noqa: E402
from contract.recorder import EpisodeRecorder  # noqa: E402
from server import manage  # noqa: E402
from server.models import Role  # noqa: E402
from server.settings import Settings  # noqa: E402

API = "/api/v1"
ROUTES = ("robot state", "robot commands", "robot state + commands", "lease heartbeat",
          "job claim", "episode upload")
# How a robot's link talks: a heartbeat and a command poll of their own (separate), or the
# state report in the body of the poll (one-trip, control.link.server since issue #30).
LINKS = ("separate", "one-trip")
UVICORN = ("asyncio/h11", "uvloop/httptools")


@dataclass(frozen=True)
class Fleet:
    robots: int
    seconds: float = 20.0
    state_hz: float = 10.0  # each robot's state reports
    command_hz: float = 10.0  # and command polls (control.link.server.LinkConfig)
    workers: int = 8
    worker_hz: float = 1.0  # each worker's lease heartbeat, and its claim attempt
    viewers: int = 8
    uploads_per_robot_minute: float = 1.0
    warmup: float = 3.0  # s of the same load first, not counted (connections, caches)
    # Server processes behind one address, on the one database (PostgreSQL, relaying their
    # events), as `robocopilot server --processes N` runs them: the kernel hands each new
    # connection to one of them.
    processes: int = 1
    link: str = "separate"  # LINKS; one-trip reports at the poll rate, in the poll
    # uvicorn's event loop and HTTP parser (UVICORN): the standard library's asyncio and h11,
    # or uvloop and httptools (C).
    uvicorn: str = "asyncio/h11"

    def offered(self) -> dict[str, float]:
        """Requests per second, per route."""
        robots = ({"robot state + commands": self.robots * self.command_hz}
                  if self.link == "one-trip" else
                  {"robot state": self.robots * self.state_hz,
                   "robot commands": self.robots * self.command_hz})
        return {**robots,
                "lease heartbeat": self.workers * self.worker_hz,
                "job claim": self.workers * self.worker_hz,
                "episode upload": self.robots * self.uploads_per_robot_minute / 60.0}

    @property
    def uploads(self) -> int:
        return math.ceil(self.offered()["episode upload"] * self.seconds)


# ---------------------------------------------------------------------------------------
# The fleet's server: robots registered, jobs leased, episodes ready to upload


def _episode_archive(root: Path, session_id: str, index: int) -> Path:
    """A small real episode (5 s at 10 Hz, a take-over in it), packed."""
    schema = EpisodeSchema.of(position=("float32", (17,)), action=("float32", (20,)))
    recorder = EpisodeRecorder(root, schema, task="pick", session_id=session_id,
                               operator="fleet", fps=10, cameras={}, seed=index, realtime=False)
    recorder.start()
    for i in range(50):
        human = 20 <= i < 30
        recorder.append({"t": i / 10, "source": Source.HUMAN if human else Source.POLICY,
                         "mode": Mode.TELEOP if human else Mode.POLICY,
                         "position": np.full(17, i, np.float32),
                         "action": np.full(20, i, np.float32)}, {})
    path = root / f"episode-{index}.tar"
    path.write_bytes(pack(recorder.finish(Labels(success=True))))
    return path


def prepare(base: str, settings: Settings, fleet: Fleet, scratch: Path) -> dict[str, Any]:
    """What the load generator needs: tokens, robot ids, leased jobs, archives."""
    tokens = {role: manage.create_token(settings, role, f"fleet-{role.value}",
                                        operator=f"fleet-{role.value}") for role in Role}
    with httpx.Client(base_url=base + API, timeout=30) as http:
        def call(method: str, path: str, role: Role, **kw: Any) -> Any:
            r = http.request(method, path, headers={"Authorization": f"Bearer {tokens[role]}"},
                             **kw)
            r.raise_for_status()
            return r.json() if r.content else None

        robots = [call("POST", "/robots", Role.CONTROL,
                       json={"name": f"robot-{i:03d}", "backend": "sim", "task": "pick"})["id"]
                  for i in range(fleet.robots)]
        session_id = call("POST", "/sessions", Role.OPERATOR,
                          json={"name": "fleet", "task": "pick"})["id"]
        leases = []
        for i in range(fleet.workers):
            call("POST", "/jobs", Role.OPERATOR,
                 json={"kind": "from_scratch", "session_id": session_id, "params": {}})
            job = call("POST", "/jobs/claim", Role.WORKER, json={"worker": f"worker-{i}"})
            leases.append((job["id"], job["lease"]))
    archives = [str(_episode_archive(scratch, session_id, i)) for i in range(fleet.uploads)]
    return {"base": base, "tokens": {r.value: t for r, t in tokens.items()}, "robots": robots,
            "leases": leases, "archives": archives, "fleet": asdict(fleet),
            "scratch": str(scratch)}


# ---------------------------------------------------------------------------------------
# The load generator (its own process, and its hey children)

HEY = "hey"


@dataclass
class Link:
    """One robot's link on one route, driven by hey: a closed loop held to ``rate``."""
    route: str
    proc: subprocess.Popen[bytes]
    output: Path
    launched: float  # loop time

    def rows(self, start: float, end: float) -> list[tuple[float, int]]:
        """(latency s, status) of the requests hey sent in [start, end) (loop time)."""
        self.proc.wait()
        rows = []
        # response-time,DNS+dialup,DNS,Request-write,Response-delay,Response-read,status-code,offset
        for line in self.output.read_text().splitlines()[1:]:
            fields = line.split(",")
            sent = self.launched + float(fields[7])
            if start <= sent < end:
                rows.append((float(fields[0]), int(fields[6])))
        return rows


def launch_link(route: str, url: str, method: str, token: str | None, body: Path | None,
                rate: float, seconds: float, output: Path, launched: float) -> Link:
    if shutil.which(HEY) is None:
        raise SystemExit("the fleet benchmark drives its robots with hey: apt-get install hey")
    cmd = [HEY, "-z", f"{seconds:.3f}s", "-c", "1", "-q", f"{rate:g}", "-m", method,
           "-t", "30", "-o", "csv", "-disable-compression"]
    if token:
        cmd += ["-H", f"Authorization: Bearer {token}"]
    if body is not None:
        cmd += ["-T", "application/json", "-D", str(body)]
    with output.open("wb") as out:
        proc = subprocess.Popen([*cmd, url], stdout=out, stderr=subprocess.DEVNULL)
    return Link(route, proc, output, launched)


def _descendants(pid: int) -> list[int]:
    """``pid`` and every live process under it (uvicorn's workers under their supervisor)."""
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        found.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError):  # gone meanwhile
                todo += [int(c) for c in task.read_text().split()]
    return found


def _cpu_of(pids: list[int]) -> float:
    """CPU seconds of ``pids`` and their descendants, as they stand now."""
    total = 0.0
    for pid in {d for p in pids for d in _descendants(p)}:
        with contextlib.suppress(OSError):  # ended between the listing and the read
            total += _cpu_seconds(pid)
    return total


async def _stream(start: float, period: float, phase: float, until: float,
                  send: Callable[[float], Awaitable[None]], tasks: set[asyncio.Task]) -> None:
    """Fire ``send(scheduled)`` at start + phase + k·period, never waiting for answers."""
    k = 0
    loop = asyncio.get_running_loop()
    while True:
        at = start + phase + k * period
        if at >= until:
            return
        delay = at - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        task = asyncio.create_task(send(at))
        tasks.add(task)
        task.add_done_callback(tasks.discard)
        k += 1


async def _viewer(base: str, token: str, stop: asyncio.Event, counting: asyncio.Event,
                  delays: list[float]) -> None:
    """A console on the event stream: how old each robot state is when it arrives."""
    async with (httpx.AsyncClient(timeout=None) as client,
                client.stream("GET", f"{base}{API}/events", params={"token": token}) as r):
        kind = ""
        async for line in r.aiter_lines():
            if stop.is_set():
                return
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:") and kind == "robot":
                sent = json.loads(line[5:]).get("last_heartbeat_at")
                if sent and counting.is_set():
                    at = datetime.fromisoformat(sent.replace("Z", "+00:00")).timestamp()
                    delays.append(time.time() - at)


async def generate(plan: dict[str, Any], phase: str) -> dict[str, Any]:
    fleet = Fleet(**plan["fleet"])
    base, tokens = plan["base"], plan["tokens"]
    headers = {role: {"Authorization": f"Bearer {t}"} for role, t in tokens.items()}
    archives = [Path(p).read_bytes() for p in plan["archives"]]
    scratch = Path(plan["scratch"])
    records: dict[str, list[tuple[float, int]]] = {}
    limits = httpx.Limits(max_connections=512, max_keepalive_connections=512)
    client = httpx.AsyncClient(base_url=base + API, limits=limits, timeout=30)
    loop = asyncio.get_running_loop()
    tasks: set[asyncio.Task] = set()

    def sender(route: str, method: str, path: str, role: str | None,
               body: Callable[[], dict[str, Any]] | None = None,
               content: Callable[[], bytes] | None = None
               ) -> Callable[[float], Awaitable[None]]:
        out = records.setdefault(route, [])

        async def send(scheduled: float) -> None:
            counted = measured_from <= scheduled < until
            try:
                r = await client.request(method, path, headers=headers.get(role or "", {}),
                                         json=body() if body else None,
                                         content=content() if content else None)
                code = r.status_code
            except httpx.HTTPError:
                code = 0
            if counted:
                out.append((loop.time() - scheduled, code))

        return send

    start = loop.time() + 1.0
    measured_from = start + fleet.warmup
    until = measured_from + fleet.seconds
    streams = []
    links: list[Link] = []
    state_file = scratch / "state.json"
    state_file.write_text(json.dumps({"mode": "policy", "in_control": "policy",
                                      "loop_hz": 500.0, "alerts": []}))

    def link(route: str, path: str, role: str | None, body: Path | None, rate: float,
             i: int) -> None:
        now = loop.time()
        links.append(launch_link(route, base + API + path, "GET" if role is None else "POST",
                                 tokens[role] if role else None, body, rate,
                                 until - now + 1.0, scratch / f"{phase}-{route}-{i}.csv", now))

    # The robots' links: the same processes and rates in both phases, so that the baseline
    # differs from the fleet only in what is asked.
    for i, robot in enumerate(plan["robots"]):
        if phase == "baseline" and fleet.link == "one-trip":
            link("health", "/health", None, None, fleet.command_hz, 2 * i)
        elif phase == "baseline":
            link("health", "/health", None, None, fleet.state_hz, 2 * i)
            link("health", "/health", None, None, fleet.command_hz, 2 * i + 1)
        elif fleet.link == "one-trip":
            link("robot state + commands", f"/robots/{robot}/commands/next", "control",
                 state_file, fleet.command_hz, i)
        else:
            link("robot state", f"/robots/{robot}/heartbeat", "control", state_file,
                 fleet.state_hz, i)
            link("robot commands", f"/robots/{robot}/commands/next", "control", None,
                 fleet.command_hz, i)
    others = fleet.workers * 2 * fleet.worker_hz + fleet.offered()["episode upload"]
    if phase == "baseline":
        streams.append((1.0 / others, 0.0, sender("health", "GET", "/health", None)))
    else:
        for i, (job, lease) in enumerate(plan["leases"]):
            offset = i / max(1, fleet.workers)
            streams.append((1 / fleet.worker_hz, offset / fleet.worker_hz, sender(
                "lease heartbeat", "POST", f"/jobs/{job}/heartbeat", "worker",
                body=lambda lease=lease: {"lease": lease, "progress": 0.5})))
            streams.append((1 / fleet.worker_hz, (offset + 0.5) / fleet.worker_hz, sender(
                "job claim", "POST", "/jobs/claim", "worker",
                body=lambda i=i: {"worker": f"worker-{i}"})))
        if archives:
            pending = iter(archives)
            streams.append((fleet.seconds / len(archives), fleet.warmup + 0.5, sender(
                "episode upload", "POST", "/episodes", "control",
                content=lambda: next(pending))))
    stop, counting = asyncio.Event(), asyncio.Event()
    delays: list[float] = []
    viewers = ([asyncio.create_task(_viewer(base, tokens["viewer"], stop,
                                            counting, delays))
                for j in range(fleet.viewers)] if phase == "fleet" else [])
    pids = [ln.proc.pid for ln in links]
    marks: dict[str, float] = {}

    def cpu_now() -> float:
        own = resource.getrusage(resource.RUSAGE_SELF)
        return own.ru_utime + own.ru_stime + _cpu_of(pids)

    async def measuring() -> None:
        await asyncio.sleep(max(0.0, measured_from - loop.time()))
        marks["cpu0"] = cpu_now()
        counting.set()
        print("measuring", flush=True)  # the parent reads the server's CPU from here
        await asyncio.sleep(max(0.0, until - loop.time()))
        marks["cpu1"] = cpu_now()  # the window's, not the backlog's after it
        counting.clear()
        print("measured", flush=True)

    await asyncio.gather(measuring(),
                         *(_stream(start, p, ph, until, send, tasks) for p, ph, send in streams))
    if tasks:
        await asyncio.wait(list(tasks), timeout=30)
    stop.set()
    for v in viewers:
        v.cancel()
    await asyncio.gather(*viewers, return_exceptions=True)
    await client.aclose()
    for ln in links:
        records.setdefault(ln.route, []).extend(ln.rows(measured_from, until))
    elapsed = fleet.seconds
    routes = {}
    for route, rows in records.items():
        latency = [s * 1e3 for s, code in rows if 200 <= code < 300]
        routes[route] = {
            "sent": len(rows), "ok": len(latency), "errors": len(rows) - len(latency),
            "achieved_per_s": len(latency) / elapsed,
            "p50_ms": percentile(latency, 50), "p99_ms": percentile(latency, 99),
            "max_ms": max(latency) if latency else float("nan"),
            "error_codes": sorted({code for _, code in rows if not 200 <= code < 300})}
    sse = [d * 1e3 for d in delays]
    return {"routes": routes, "seconds": elapsed,
            "generator_cpu_s": marks["cpu1"] - marks["cpu0"],
            "sse": {"events": len(sse), "p50_ms": percentile(sse, 50),
                    "p99_ms": percentile(sse, 99), "max_ms": max(sse) if sse else float("nan")}}


# ---------------------------------------------------------------------------------------
# Running it


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_phase(plan_file: Path, phase: str, server_pids: list[int]) -> dict[str, Any]:
    """The generator's run; the server processes' CPU time over its measured window (the
    generator says when that opens and closes), with how many processes it was read from
    (uvicorn's workers and their supervisor)."""
    proc = subprocess.Popen([sys.executable, __file__, "--generate", str(plan_file), phase],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    cpu: dict[str, float] = {}
    counted = 0
    last = ""
    for line in proc.stdout:
        last = line.strip() or last
        if last in ("measuring", "measured"):
            cpu[last] = _cpu_of(server_pids)
            counted = len({d for p in server_pids for d in _descendants(p)})
    if proc.wait() != 0:
        raise RuntimeError(f"the load generator failed ({proc.returncode})")
    result: dict[str, Any] = json.loads(last)
    result["server_cpu_s"] = cpu["measured"] - cpu["measuring"]
    result["server_processes_counted"] = counted
    return result


def run_database(kind: str, url: str, data_dir: Path, fleet: Fleet, root: Path = ROOT
                 ) -> dict[str, Any]:
    # As deployed; several processes relay their events to each other (PostgreSQL).
    settings = Settings(data_dir=data_dir, database_url=url,
                        relay_events=fleet.processes > 1)
    manage.db_upgrade(settings)
    pids: list[int] = []
    with ExitStack() as stack:
        loop, http = fleet.uvicorn.split("/")
        base = stack.enter_context(uvicorn_server(settings, on_start=pids.append, root=root,
                                                  loop=loop, http=http,
                                                  workers=fleet.processes))
        scratch = stack.enter_context(tempfile.TemporaryDirectory())
        plan = prepare(base, settings, fleet, Path(scratch))
        plan_file = Path(scratch) / "plan.json"
        plan_file.write_text(json.dumps(plan))
        return {"fleet": run_phase(plan_file, "fleet", pids),
                "baseline": run_phase(plan_file, "baseline", pids)}


def print_table(kind: str, fleet: Fleet, result: dict[str, Any], console: Console,
                server: str = "") -> None:
    t = Table(title=f"{kind} · {fleet.robots} robots · {fleet.seconds:g} s"
                    + (f" · {fleet.processes} server processes" if fleet.processes > 1
                       else "")
                    + f" · {fleet.link} link · {fleet.uvicorn}"
                    + (f" · server of {server}" if server else ""))
    for col in ("route", "offered/s", "achieved/s", "p50 ms", "p99 ms", "max ms", "errors"):
        t.add_column(col, justify="left" if col == "route" else "right")
    offered = fleet.offered()
    rows = [(r, offered[r], result["fleet"]["routes"].get(r)) for r in ROUTES if r in offered]
    rows.append(("health (baseline)", sum(offered.values()),
                 result["baseline"]["routes"].get("health")))
    for route, rate, m in rows:
        if m is None:
            continue
        t.add_row(route, f"{rate:.1f}", f"{m['achieved_per_s']:.1f}", f"{m['p50_ms']:.1f}",
                  f"{m['p99_ms']:.1f}", f"{m['max_ms']:.0f}",
                  f"{m['errors']}" + (f" {m['error_codes']}" if m["errors"] else ""))
    console.print(t)
    f, b = result["fleet"], result["baseline"]

    def cpu(r: dict[str, Any], key: str) -> str:
        return f"{r[key] / r['seconds']:.0%}"

    def per_request(r: dict[str, Any]) -> str:
        answered = sum(m["ok"] + m["errors"] for m in r["routes"].values())
        return f"{1e3 * r['server_cpu_s'] / max(1, answered):.2f} ms"

    console.print(f"  server CPU {cpu(f, 'server_cpu_s')} of a core, {per_request(f)} a "
                  f"request (baseline {cpu(b, 'server_cpu_s')}, {per_request(b)}); "
                  f"load generator {cpu(f, 'generator_cpu_s')} "
                  f"({cpu(b, 'generator_cpu_s')}); "
                  f"SSE delay p50 {f['sse']['p50_ms']:.0f} ms, p99 {f['sse']['p99_ms']:.0f} ms, "
                  f"max {f['sse']['max_ms']:.0f} ms over {f['sse']['events']} events")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, action="append")
    p.add_argument("--db", action="append", choices=("sqlite", "postgresql"))
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--processes", type=int, action="append",
                   help="server processes (PostgreSQL only beyond 1); repeat to compare")
    p.add_argument("--link", action="append", choices=LINKS,
                   help="how each robot talks: a heartbeat and a poll of their own "
                        "(separate), or its report in the poll (one-trip); repeat to compare "
                        "(default: separate)")
    p.add_argument("--uvicorn", action="append", choices=UVICORN,
                   help="the server's event loop and HTTP parser; repeat to compare "
                        "(default: asyncio/h11)")
    p.add_argument("--before", type=Path, metavar="CHECKOUT",
                   help="also run each fleet against this other checkout's server, first "
                        "(e.g. a git worktree of an earlier commit; same migrations)")
    p.add_argument("--generate", nargs=2, metavar=("PLAN", "PHASE"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.generate:
        plan = json.loads(Path(args.generate[0]).read_text())
        print(json.dumps(asyncio.run(generate(plan, args.generate[1]))))
        return
    console = Console()
    results: dict[str, Any] = {"machine": machine(), "runs": []}
    servers = [("before", args.before.resolve())] if args.before else []
    servers.append(("this", ROOT))
    for kind in args.db or ["sqlite", "postgresql"]:
        for robots, processes, link, uv in itertools.product(
                args.robots or [8, 32, 64], args.processes or [1], args.link or ["separate"],
                args.uvicorn or ["asyncio/h11"]):
            if processes > 1 and kind != "postgresql":
                continue  # processes share their events through PostgreSQL
            fleet = Fleet(robots, args.seconds, processes=processes, link=link, uvicorn=uv)
            for server, checkout in servers:
                with tempfile.TemporaryDirectory() as root, \
                        database(kind, Path(root)) as (url, _):
                    result = run_database(kind, url, Path(root) / "data", fleet, checkout)
                print_table(kind, fleet, result, console,
                            f"{checkout.name} ({server})" if args.before else "")
                results["runs"].append({"database": kind, "server": server,
                                        "checkout": checkout.name, "config": asdict(fleet),
                                        **result})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fleet.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
