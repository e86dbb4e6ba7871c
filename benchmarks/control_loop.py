"""The joint loop on the simulation backend at 500 Hz in real time: achieved rate, jitter,
overruns and compute per cycle as a fraction of the period.

Baseline, same run, same runtime: the fixed-rate loop with an empty cycle — the jitter and
rate the scheduler itself gives on this machine, below which the control code cannot go.
The measured row runs the full control core (devices, safety, grab observer, bilateral /
policy commands) in POLICY mode with the scripted policy on its worker thread, plus the
MuJoCo step of follower and leader (on hardware the motors do that part).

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
from control.controller import ControlCore, ControllerConfig
from control.inputs import Button, InputBus
from control.loop import FixedRateLoop, LoopMetrics
from control.policy import PolicyRunner, RunnerConfig
from control.robot import models
from control.scripted_policy import ExpertPolicy
from control.tasks.env import TaskEnv
from control.tasks.pick import PickTask
from control.timing import Timing


def empty_loop(seconds: float, period: float) -> LoopMetrics:
    loop = FixedRateLoop(period, realtime=True)
    return loop.run(lambda k: True, max_cycles=int(seconds / period))


def control_loop(seconds: float, period: float) -> LoopMetrics:
    env = TaskEnv(PickTask(task_type="long_both"), with_leader=True)
    env.reset(0)
    sim = env.sim
    assert sim.leader is not None and sim.leader_robot is not None
    arm = [env.layout.index(n) for n in sim.leader.joint_names]
    q = sim.follower.read().position[arm]
    sim.set_leader_positions(dict(zip(sim.leader.joint_names, q, strict=True)))
    sim.forward()
    lower, upper = env.joint_limits
    runner = PolicyRunner(ExpertPolicy(PickTask(task_type="long_both"), models.follower()),
                          env.layout.size, lower, upper,
                          RunnerConfig(replan_every=1, lockstep=False))
    runner.start()
    bus = InputBus()
    core = ControlCore(env.robot, sim.leader_robot, sim.follower, sim.leader, sim.base, bus,
                       runner, lambda: env.task.objects(sim),
                       ControllerConfig(timing=Timing(joint_period=period)))
    bus.press(Button.START, "benchmark")
    loop = FixedRateLoop(period, realtime=True)

    def cycle(_: int) -> bool:
        core.cycle(sim.time)
        sim.step(1)
        return True

    try:
        metrics = loop.run(cycle, max_cycles=int(seconds / period))
    finally:
        runner.close()
    return metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="wall time per row")
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    period = 1.0 / args.rate
    rows = {"empty loop (baseline)": empty_loop(args.seconds, period),
            "control core + sim step": control_loop(args.seconds, period)}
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
