"""The joint loop on the simulation backend at 500 Hz in real time: achieved rate, jitter,
overruns and compute per cycle as a fraction of the period.

Baseline, same run, same runtime: the fixed-rate loop with an empty cycle — the jitter and
rate the scheduler itself gives on this machine, below which the control code cannot go.
The measured row runs the control process as `robocopilot control` builds it
(`control.process`): the full control core (devices, safety, grab observer, bilateral /
policy commands) in POLICY mode with the scripted policy on its worker thread, the MuJoCo
step of follower and leader (on hardware the motors do that part) and the session around
them, for `pick` episodes back to back.

Usage: python benchmarks/control_loop.py [--seconds 60] [--rate 500] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from rich.console import Console
from rich.table import Table

import control  # noqa: F401  (offscreen GL backend before MuJoCo loads)
from control.core.loop import FixedRateLoop, LoopMetrics
from control.process import ControlProcessConfig, build_control_process


def empty_loop(seconds: float, period: float) -> LoopMetrics:
    loop = FixedRateLoop(period, realtime=True)
    return loop.run(lambda k: True, max_cycles=int(seconds / period))


def control_process(seconds: float, rate: float) -> LoopMetrics:
    """The control process as `robocopilot control` builds it, on the simulated robot in
    real time, its scripted policy on the worker thread: episodes of `pick` back to back
    for about ``seconds`` of wall time."""
    config = ControlProcessConfig(task="pick", policy="scripted", operator="none", rate=rate,
                                  realtime=True, episodes=max(1, round(seconds / 6)))
    process = build_control_process(config)
    try:
        process.run(lambda e: None)
        return process.session.metrics()
    finally:
        process.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="wall time per row")
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    period = 1.0 / args.rate
    rows = {"empty loop (baseline)": empty_loop(args.seconds, period),
            "control process (pick, scripted policy)": control_process(args.seconds,
                                                                       args.rate)}
    table = Table(title=f"Joint loop at {args.rate:g} Hz, {args.seconds:g} s wall each "
                        f"({platform.machine()})")
    for col in ("loop", "achieved Hz", "jitter p50 ms", "p99 ms", "max ms", "overruns",
                "compute mean", "p99", "max"):
        table.add_column(col, justify="left" if col == "loop" else "right")
    for name, m in rows.items():
        table.add_row(name, f"{m.achieved_hz:.1f}", f"{m.jitter_p50_ms:.3f}",
                      f"{m.jitter_p99_ms:.3f}", f"{m.jitter_max_ms:.3f}", str(m.overruns),
                      f"{m.compute_mean_frac:.1%}", f"{m.compute_p99_frac:.1%}",
                      f"{m.compute_max_frac:.1%}")
    Console(width=130).print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "control_loop.json").write_text(json.dumps(
        {"meta": {"machine": platform.machine(), "python": platform.python_version(),
                  "rate_hz": args.rate, "seconds": args.seconds},
         "rows": {k: v.to_dict() for k, v in rows.items()}}, indent=2) + "\n")


if __name__ == "__main__":
    main()
