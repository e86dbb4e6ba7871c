"""Simulation speed per task: control steps/s and real-time factor, with and without cameras.

Baseline, measured in the same run on the same world: bare `mujoco.mj_step` with the motors
holding still — the floor below which our Python control path cannot go. Rows:
  physics only       bare mj_step, no Python control
  env, hold          TaskEnv.step with a constant action (PD + gravity feed-forward per substep)
  env + expert       the scripted expert choosing every action (IK every step)
  env + expert + cams  as above, rendering both wrist cameras every step at the given size

Usage: python benchmarks/sim.py [--tasks pick,...] [--seconds 10] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from control.tasks import TASKS, make_task
from control.tasks.env import EnvConfig, TaskEnv


def _physics_only(env: TaskEnv, sim_seconds: float) -> float:
    import mujoco  # after control/, which picks the offscreen GL backend MuJoCo loads

    env.reset(0)
    n = int(sim_seconds / env.sim.timestep)
    start = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(env.sim.model, env.sim.data)
    return time.perf_counter() - start


def _env_run(env: TaskEnv, sim_seconds: float, expert: bool) -> tuple[float, int]:
    steps = int(sim_seconds / env.config.timing.policy_period)
    done = 0
    seed = 0
    wall = 0.0
    while done < steps:
        obs = env.reset(seed)
        policy = env.task.expert(env.robot)
        hold = np.concatenate([obs.joint_position, np.zeros(3)])
        start = time.perf_counter()
        while done < steps:
            result = env.step(policy.act(obs) if expert else hold)
            obs = result.observation
            done += 1
            if result.done:
                break
        wall += time.perf_counter() - start
        seed += 1
    return wall, done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per row")
    parser.add_argument("--camera", default="96x96", help="wrist camera size HxW")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    h, w = (int(v) for v in args.camera.split("x"))
    rows = []
    for name in args.tasks.split(","):
        plain = TaskEnv(make_task(name))
        cams = TaskEnv(make_task(name), EnvConfig(image_size=(h, w)))
        wall = _physics_only(plain, args.seconds)
        physics_per_s = args.seconds / plain.sim.timestep / wall
        rows.append({"task": name, "mode": "physics only (baseline)",
                     "control_steps_per_s": physics_per_s / plain.substeps,
                     "physics_steps_per_s": physics_per_s, "realtime_factor": args.seconds / wall})
        for mode, env, expert in (("env, hold", plain, False), ("env + expert", plain, True),
                                  (f"env + expert + cams {args.camera}", cams, True)):
            wall, steps = _env_run(env, args.seconds, expert)
            sim_s = steps * env.config.timing.policy_period
            rows.append({"task": name, "mode": mode, "control_steps_per_s": steps / wall,
                         "physics_steps_per_s": steps * env.substeps / wall,
                         "realtime_factor": sim_s / wall})
        cams.sim.close()
    table = Table(title=f"Simulation speed ({platform.processor() or platform.machine()}, "
                        f"{args.seconds:g} s simulated per row)")
    for col in ("task", "mode", "control steps/s", "physics steps/s", "× real time"):
        table.add_column(col, justify="left" if col in ("task", "mode") else "right")
    for r in rows:
        table.add_row(r["task"], r["mode"], f"{r['control_steps_per_s']:.0f}",
                      f"{r['physics_steps_per_s']:.0f}", f"{r['realtime_factor']:.1f}")
    Console(width=120).print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import mujoco

    meta = {"machine": platform.machine(), "processor": platform.processor(),
            "python": platform.python_version(), "mujoco": mujoco.__version__,
            "simulated_seconds_per_row": args.seconds, "camera": args.camera}
    (out / "sim.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
