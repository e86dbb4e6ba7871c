"""benchmarks/fleet.py against SQLite with two robots for a few seconds: the robots' links
(hey) are held to their rates, the generator's own streams send every scheduled request
whatever the server's answers, and the JSON holds each route, the baseline, the CPU times
and the viewers' event delays. Speed is judged by the benchmark itself, never here: a
busy machine may answer slowly, or 503."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_short_fleet_run_sends_every_scheduled_request_and_writes_its_json(
        tmp_path: Path) -> None:
    seconds = 2.0
    done = subprocess.run([sys.executable, "benchmarks/fleet.py", "--robots", "2", "--db",
                           "sqlite", "--seconds", str(seconds), "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "sqlite · 2 robots" in done.stdout
    results = json.loads((tmp_path / "fleet.json").read_text())
    [run] = results["runs"]
    assert run["database"] == "sqlite" and run["config"]["robots"] == 2
    routes = run["fleet"]["routes"]
    # The robots' links (hey, one request at a time each) send at most their rate; the
    # generator's own streams are open loop: exactly as many as the rates ask for.
    for route, rate in (("robot state", 20.0), ("robot commands", 20.0)):
        assert 0 < routes[route]["sent"] <= rate * seconds + 2, (route, routes[route])
    for route, rate in (("lease heartbeat", 8.0), ("job claim", 8.0)):
        assert abs(routes[route]["sent"] - rate * seconds) <= 2, (route, routes[route])
    for r in routes.values():
        assert r["ok"] + r["errors"] == r["sent"]
    health = run["baseline"]["routes"]["health"]
    assert 0 < health["sent"] <= 56.0 * seconds + 4
    for phase in ("fleet", "baseline"):
        assert run[phase]["server_cpu_s"] > 0 and run[phase]["generator_cpu_s"] > 0
    # Every viewer on the event stream saw the robots' states arrive.
    assert run["fleet"]["sse"]["events"] > 0 and run["fleet"]["sse"]["p50_ms"] >= 0


def test_several_server_processes_serve_one_address_and_all_their_cpu_is_counted(
        tmp_path: Path) -> None:
    """`--processes 2`: one uvicorn supervisor with two workers on one port, as `robocopilot
    server --processes 2` deploys it; the server's CPU is read from all of them."""
    done = subprocess.run([sys.executable, "benchmarks/fleet.py", "--robots", "2", "--db",
                           "postgresql", "--processes", "2", "--seconds", "2", "--out",
                           str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 server processes" in done.stdout
    [run] = json.loads((tmp_path / "fleet.json").read_text())["runs"]
    assert run["database"] == "postgresql" and run["config"]["processes"] == 2
    for phase in ("fleet", "baseline"):
        # the supervisor and both workers (and multiprocessing's helper, where it runs one)
        assert run[phase]["server_processes_counted"] >= 3, run[phase]
        assert run[phase]["server_cpu_s"] > 0
    routes = run["fleet"]["routes"]
    assert all(r["ok"] > 0 for r in routes.values()), routes
