"""Asynchronous inference: what the robot does while the next action chunk is computed.

The same checkpoint, on the same held-out seeds of a task, with inference delayed to 0.5×,
1× and 2× the executed action horizon's duration (in simulated time: the runner's lockstep
latency, so every run is deterministic and the delay is exactly what it says), in three
modes (control.policy.chunking):

- sync, the baseline: the robot stands still while each chunk is computed;
- async: the current chunk goes on, and the new one takes over when it lands;
- rtc: real-time chunking, the new chunk inpainted on the actions committed meanwhile and
  blended in at the switch.

For each: success, the largest joint-command jump at a chunk switch (how far a command
lands from where the commands before it were heading), and the time the robot stood
waiting for a chunk per episode. The policy runs through the control process as on the
robot (its control core, the simulation at the joint rate), with nobody at the leader.

Usage: python benchmarks/async_inference.py --checkpoint CKPT [--task pick] [--episodes 10]
           [--seed 700000] [--replan 4] [--delays 0.5,1,2] [--out benchmarks/results]

A checkpoint: `robocopilot teach --task pick` writes one per round (continual-NN.pt).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import control  # noqa: F401  (offscreen GL backend before MuJoCo loads)
from control.policy.chunking import MODES
from control.policy.runner import RunnerConfig
from control.process import ControlProcessConfig, build_control_process
from learning.policy_adapter import load_policy


def run_mode(checkpoint: Path, task: str, seeds: range, mode: str, latency: float,
             replan: int, on_episode: Any) -> dict[str, Any]:
    policy = load_policy(checkpoint)
    runner = RunnerConfig(replan_every=replan, lockstep=True, simulated_latency=latency,
                          mode=mode)
    session = build_control_process(
        ControlProcessConfig(task=task, split="test", operator="none", chunking=mode),
        policy=policy, runner=runner).session
    successes, jumps, waited, switches, late = 0, [0.0], [], 0, 0
    try:
        for seed in seeds:
            policy.reseed(seed)
            assert session.runner is not None
            schedule = session.runner.schedule
            before, waited_before = len(schedule.switches), schedule.waited
            result = session.episode(seed)
            new = schedule.switches[before:]
            successes += int(result.success)
            jumps += [s.jump for s in new]
            switches += len(new)
            late += sum(s.late for s in new)
            waited.append(schedule.waited - waited_before)
            on_episode()
    finally:
        session.close()
    n = len(seeds)
    return {"mode": mode, "latency_s": latency, "episodes": n, "success_rate": successes / n,
            "max_jump_rad": max(jumps), "switches": switches, "late_switches": late,
            "waited_s_per_episode": sum(waited) / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--task", default="pick")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=700_000)
    parser.add_argument("--replan", type=int, default=4,
                        help="actions executed per chunk: the action horizon the delays are "
                             "multiples of (a chunk holds 16)")
    parser.add_argument("--delays", default="0.5,1,2", help="× the action horizon's duration")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    factors = [float(f) for f in args.delays.split(",")]
    dt = 1.0 / load_policy(args.checkpoint).checkpoint.layout.fps
    seeds = range(args.seed, args.seed + args.episodes)
    rows = []
    started = time.monotonic()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=Console(stderr=True)) as bar:
        total = bar.add_task("episodes", total=len(factors) * len(MODES) * len(seeds))
        for factor in factors:
            latency = factor * args.replan * dt
            for mode in ("sync", "async", "rtc"):
                bar.update(total, description=f"{mode} at {factor:g}× ({latency:.2f} s)")
                row = run_mode(args.checkpoint, args.task, seeds, mode, latency, args.replan,
                               lambda: bar.advance(total))
                rows.append({"delay_factor": factor, **row})
                # A line per row too: the bar only draws on a terminal.
                bar.console.print(f"{mode} at {factor:g}×: success {row['success_rate']:.0%}, "
                                  f"largest jump {row['max_jump_rad']:.4f} rad, stood "
                                  f"{row['waited_s_per_episode']:.2f} s per episode",
                                  highlight=False)
    table = Table(title=f"asynchronous inference · {args.task} · {args.episodes} test seeds · "
                        f"action horizon {args.replan} × {dt * 1000:.0f} ms")
    for col in ("delay", "mode", "success", "largest jump at a switch", "late switches",
                "stood waiting per episode"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(f"{r['delay_factor']:g}× ({r['latency_s'] * 1000:.0f} ms)", r["mode"],
                      f"{r['success_rate']:.0%}", f"{r['max_jump_rad']:.4f} rad",
                      f"{r['late_switches']}/{r['switches']}",
                      f"{r['waited_s_per_episode']:.2f} s")
    Console().print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "async_inference.json").write_text(json.dumps({
        "machine": platform.platform(), "processor": platform.processor(),
        "checkpoint": args.checkpoint.name, "task": args.task, "seeds": [seeds.start, seeds.stop],
        "replan": args.replan, "dt_s": dt, "wall_s": time.monotonic() - started, "rows": rows},
        indent=1))


if __name__ == "__main__":
    main()
