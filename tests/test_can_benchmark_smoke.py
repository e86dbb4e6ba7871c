"""benchmarks/can_bus.py at one slow rate: the full bimanual cycle runs end to end against
the emulators in this process and in a process of their own, the host-alone baselines split
their CPU, and the JSON it promises is written. Speed is judged by the benchmark itself,
never here."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_one_rate_and_the_host_alone_baseline_write_the_promised_json(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = importlib.util.spec_from_file_location("bench_can", ROOT / "benchmarks" / "can_bus.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.setattr(bench, "RATES", (50,))
    monkeypatch.setattr(sys, "argv", ["can_bus.py", "--seconds", "0.4", "--out", str(tmp_path)])
    bench.main()
    result = json.loads((tmp_path / "can_bus.json").read_text())
    assert set(result["rows"]) == set(bench.SWEEPS)
    for rows in result["rows"].values():
        (row,) = rows
        # End to end: whole cycles answered on all four buses (the rate a loaded machine
        # reaches is the benchmark's to report, not this test's to judge).
        assert row["target_hz"] == 50 and row["replies"] >= 32 and row["replies"] % 8 == 0
        assert row["host_cpu_mean_us"] > 0 and row["emulators_cpu_us"] > 0
    assert set(result["host_alone"]) == set(bench.HOST_ALONE)
    for alone in result["host_alone"].values():
        assert alone["missing"] == 0 and alone["cycles"] == 200
        assert 0 < alone["transport_us"] < alone["host_cpu_mean_us"]
    paths = {name: a["via"] for name, a in result["host_alone"].items()}
    assert paths == {"unixcan, socket path": "SocketLink",
                     "unixcan, python-can's socketcan code (baseline)":
                         "python-can socketcan code",
                     "virtual": "MessageLink"}
    # DESIGN §6: an 8-byte frame is 111 bit times nominal, 135 with worst-case stuffing;
    # a command and an 8-byte reply per motor, 8 motors, 1 Mbit/s.
    assert result["computed_limit_hz"] == pytest.approx(
        {"nominal": 1e6 / (8 * 222), "worst-case stuffing": 1e6 / (8 * 270)})
