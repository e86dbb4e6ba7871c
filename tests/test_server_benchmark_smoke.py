"""benchmarks/server.py in quick mode against SQLite: it runs end to end on a real uvicorn
server, writes the JSON it promises, and the claim run never hands a job out twice. Speed
is judged by the benchmark itself, never here."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_server", ROOT / "benchmarks" /
                                                  "server.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def test_quick_run_on_sqlite_writes_the_promised_json(bench: ModuleType, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    bench.main(["--quick", "--db", "sqlite", "--out", str(tmp_path)])
    assert "API latency" in capsys.readouterr().out
    results = json.loads((tmp_path / "server.json").read_text())

    assert results["quick"] is True
    assert {"platform", "cpu", "cores", "python"} <= results["machine"].keys()
    assert list(results["databases"]) == ["sqlite"]
    one = results["databases"]["sqlite"]
    assert one["database"] == "sqlite" and one["version"]

    assert set(one["latency"]) == {"health", "statistics", "heartbeat"}
    for name, rows in one["latency"].items():
        assert [r["concurrency"] for r in rows] == list(bench.CONCURRENCY) == [1, 16, 64]
        for r in rows:
            # Every client is measured at least once, and none of 64 concurrent writers
            # on SQLite is refused (the write lock is taken on the route's own thread).
            assert r["requests"] >= r["concurrency"]
            assert r["errors"] == 0, (name, r)
            assert 0 < r["p50_ms"] <= r["p99_ms"] and r["rps"] > 0

    claims = one["claims"]
    assert claims["jobs"] == bench.QUICK.jobs
    assert claims["claimed"] == claims["jobs"] == claims["running"]
    assert claims["double_claims"] == 0
    assert claims["unclaimed_or_mismatched"] == 0 and claims["errors"] == 0
    assert claims["claims_per_s"] > 0

    stats = one["statistics"]
    assert stats["episodes"] == bench.QUICK.stats_episodes
    for key in ("endpoint_ms_median", "endpoint_ms_min", "load_rows_ms_median",
                "pure_ms_median"):
        assert stats[key] > 0

    # The 50 MiB bodies are refused from their headers: 401 without a valid token, 413 for
    # a valid one over the JSON cap; health answered while the flood went on.
    hostile = one["hostile_bodies"]
    assert [(r["case"], r["status"]) for r in hostile["refusals"]] == [
        ("no token", 401), ("unknown token", 401), ("operator token", 413)]
    assert [h["while"] for h in hostile["health"]] == ["nothing else",
                                                       "4 clients flood 20 MiB bodies"]
    assert all(0 < h["p50_ms"] <= h["p99_ms"] <= h["max_ms"] for h in hostile["health"])
    assert hostile["health"][1]["flood_mib_sent"] > 0
