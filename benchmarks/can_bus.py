"""The full bimanual joint cycle on CAN: 4 buses × 8 MIT motors (two arms, two leaders)
against the motor emulators, at the highest rate it sustains.

Each cycle does what the control core does (control/controller.py): it reads the replies
to the previous cycle's commands, then sends all 32 new commands, 8 per bus and a frame
per bus in turn (control.hardware.bus.write_buses, as control.hardware.backend.JointGroup
does), so the four buses work in parallel and the replies travel while the loop sleeps.
The emulators' 1 Mbit/s timing model serializes every command and reply at its frame's
bit time from the moment the host sent it, so a reply comes no earlier than on real
hardware.

Baselines, same run: the computed bus limit (DESIGN §6: 206–250 µs per motor per cycle,
here with the 8-byte replies the emulators send) and the same cycle with the timing model
off, which is what host and emulators alone allow.

A rate counts as sustained when the loop achieves 98 % of it and at most 0.1 % of the
replies are missing. "host CPU" is the loop thread's own CPU time per cycle (sending,
decoding, bookkeeping), as against the wall time a cycle takes waiting for the bus;
"emulators CPU" is what the four emulator threads spent per cycle in the same interpreter.

A third baseline, "host alone", runs the host's side of the cycle with no emulator in the
process (the replies are queued between cycles, outside the timed part) and splits its
CPU into python-can's `virtual` transport (a send to one listener and a receive, timed on
their own) and the project's code (packing, decoding, matching, bookkeeping): that share
is what stays on real buses, where socketcan's send and receive are a system call each.

Usage: python benchmarks/can_bus.py [--seconds 3] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import uuid
from pathlib import Path

import can
import numpy as np
from rich.console import Console
from rich.table import Table

from control.devices import MotorCommand
from control.hardware.bus import MitMotorBus, MotorSpec, write_buses
from control.hardware.emulator import EmulatedMotor, MotorEmulator
from control.hardware.mit import MotorReply, frame_bits, model_named, pack_reply
from control.loop import FixedRateLoop

BUSES = ("left_arm", "right_arm", "left_leader", "right_leader")
MODELS = ["qdd_20nm_9to1"] * 2 + ["qdd_12nm_40to1"] * 2 + ["qdd_3nm_10to1"] * 4
BITRATE = 1_000_000
REPLY_BYTES = 8
RATES = (560, 500, 460, 430, 400, 375, 350, 325, 300, 250, 200, 150, 100)
COMMAND = MotorCommand.pd(np.zeros(8), kp=np.full(8, 5.0), kd=np.full(8, 0.2))


def bus_limit_hz(motors: int, worst_case_stuffing: bool) -> float:
    per_motor = (frame_bits(8, worst_case_stuffing)
                 + frame_bits(REPLY_BYTES, worst_case_stuffing)) / BITRATE
    return 1.0 / (motors * per_motor)


def host_cycle(buses: list[MitMotorBus], k: int) -> float:
    """What the control core does on the buses each cycle: read the replies to the last
    cycle's commands, then send the next ones, a frame per bus in turn; its CPU seconds."""
    t0 = time.thread_time()
    if k > 0:
        for b in buses:
            b.read()
    write_buses([(b, COMMAND) for b in buses])
    return time.thread_time() - t0


def run_rate(rate: float, seconds: float, timing: bool) -> dict[str, float]:
    tag = uuid.uuid4().hex[:8]
    emulators = [MotorEmulator(f"{name}-{tag}", [EmulatedMotor(i + 1, model_named(m))
                                                  for i, m in enumerate(MODELS)],
                               bitrate=BITRATE if timing else None) for name in BUSES]
    for e in emulators:
        e.start()
    # The deadline: a period, so that a reply that needs longer than the bus allows at this
    # rate is counted late (or missing) rather than stalling the loop.
    buses = [MitMotorBus(f"{name}-{tag}", "virtual",
                         [MotorSpec(i + 1, m, f"{name}_{i + 1}") for i, m in enumerate(MODELS)],
                         reply_timeout=1.0 / rate, enable_timeout=0.2)
             for name in BUSES]
    try:
        for b in buses:
            b.enable()
        cpu = np.zeros(int(seconds * rate) + 1)

        def cycle(k: int) -> bool:
            cpu[k] = host_cycle(buses, k)
            return True

        loop = FixedRateLoop(1.0 / rate, realtime=True)
        m = loop.run(cycle, max_cycles=len(cpu))
        for b in buses:
            b.read()  # the last cycle's replies
        replies = sum(b.stats.cycles for b in buses) * 8
        missing = sum(b.stats.missing for b in buses)
        late = sum(b.stats.late for b in buses)
        emulator_cpu = sum(e.cpu_seconds() for e in emulators)
    finally:
        for b in buses:
            b.disable()
            b.close()
        for e in emulators:
            e.stop()
    return {"target_hz": rate, "achieved_hz": m.achieved_hz,
            "sustained": m.achieved_hz >= 0.98 * rate and missing <= 1e-3 * replies,
            "jitter_p99_ms": m.jitter_p99_ms, "overruns": m.overruns,
            "cycle_wall_mean_ms": 1e3 * m.compute_mean_frac * m.period_s,
            "host_cpu_mean_us": 1e6 * float(cpu.mean()),
            "host_cpu_p99_us": 1e6 * float(np.percentile(cpu, 99)),
            "emulators_cpu_us": 1e6 * emulator_cpu / max(1, m.cycles),
            "replies": replies, "missing": missing, "late": late}


def host_alone(cycles: int) -> dict[str, float]:
    """The host's side of the cycle, with no emulator thread: far-side buses in this thread
    queue each cycle's replies between cycles, outside the timed part."""
    tag = uuid.uuid4().hex[:8]
    specs = [MotorSpec(i + 1, m, f"motor_{i + 1}") for i, m in enumerate(MODELS)]
    # The replies are queued before each read, so the deadline never makes it wait; a long
    # one keeps a loaded machine (the far side's sends) from counting them late.
    buses = [MitMotorBus(f"{name}-{tag}", "virtual", specs, reply_timeout=1.0)
             for name in BUSES]
    far = [can.Bus(channel=f"{name}-{tag}", interface="virtual") for name in BUSES]
    replies = [can.Message(arbitration_id=0, is_extended_id=False, data=pack_reply(
        MotorReply(s.motor_id, 0.1, 0.0, 0.0, 40), model_named(str(s.model)))) for s in specs]
    cpu = np.zeros(cycles)
    try:
        for k in range(cycles):
            cpu[k] = host_cycle(buses, k)
            for f in far:
                while f.recv(0.0) is not None:
                    pass
                for r in replies:
                    f.send(r)
        missing = sum(b.stats.missing for b in buses)
        # python-can's share, timed on its own: a frame sent to one listener, then received.
        t0 = time.thread_time()
        for _ in range(cycles):
            far[0].send(replies[0])
            buses[0]._bus.recv(0.0)
        transport = 32 * (time.thread_time() - t0) / cycles
    finally:
        for b in buses:
            b.close()
        for f in far:
            f.shutdown()
    mean = float(cpu[1:].mean())
    return {"cycles": cycles, "host_cpu_mean_us": 1e6 * mean,
            "host_cpu_p99_us": 1e6 * float(np.percentile(cpu[1:], 99)),
            "python_can_us": 1e6 * transport, "own_code_us": 1e6 * (mean - transport),
            "rate_limit_hz": 1.0 / mean, "missing": missing}


def sweep(seconds: float, timing: bool) -> list[dict[str, float]]:
    """Rates from the top down until one is sustained (the ones above show why not)."""
    rows = []
    for rate in RATES:
        rows.append(run_rate(rate, seconds, timing))
        if rows[-1]["sustained"]:
            break
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per rate")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    limits = {"nominal": bus_limit_hz(8, False), "worst-case stuffing": bus_limit_hz(8, True)}
    results = {"timing on": sweep(args.seconds, True),
               "timing off (baseline)": sweep(args.seconds, False)}
    alone = host_alone(int(500 * args.seconds))
    console = Console(width=170)
    console.print(f"computed bus limit, 8 motors, 8-byte command + {REPLY_BYTES}-byte reply at "
                  f"1 Mbit/s: {limits['nominal']:.0f} Hz nominal, "
                  f"{limits['worst-case stuffing']:.0f} Hz worst-case stuffing")
    table = Table(title=f"4 buses × 8 motors, {args.seconds:g} s per rate "
                        f"({platform.machine()}, {os.cpu_count()} CPUs)")
    for col in ("run", "target Hz", "achieved Hz", "sustained", "jitter p99 ms", "overruns",
                "cycle wall ms", "host CPU µs", "p99 µs", "emulators CPU µs", "missing",
                "late"):
        table.add_column(col, justify="left" if col == "run" else "right")
    for name, rows in results.items():
        for r in rows:
            table.add_row(name, f"{r['target_hz']:.0f}", f"{r['achieved_hz']:.1f}",
                          "yes" if r["sustained"] else "no", f"{r['jitter_p99_ms']:.3f}",
                          str(r["overruns"]), f"{r['cycle_wall_mean_ms']:.3f}",
                          f"{r['host_cpu_mean_us']:.0f}", f"{r['host_cpu_p99_us']:.0f}",
                          f"{r['emulators_cpu_us']:.0f}", f"{r['missing']}/{r['replies']}",
                          str(r["late"]))
    console.print(table)
    console.print(
        f"host alone (no emulator in the process), {alone['cycles']:.0f} cycles: "
        f"{alone['host_cpu_mean_us']:.0f} µs CPU per cycle (p99 {alone['host_cpu_p99_us']:.0f}), "
        f"of which python-can's virtual transport {alone['python_can_us']:.0f} µs and the "
        f"project's code {alone['own_code_us']:.0f} µs; the host alone would run at up to "
        f"{alone['rate_limit_hz']:.0f} Hz")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "can_bus.json").write_text(json.dumps(
        {"meta": {"machine": platform.machine(), "cpus": os.cpu_count(),
                  "python": platform.python_version(), "seconds_per_rate": args.seconds,
                  "buses": len(BUSES), "motors_per_bus": 8, "bitrate": BITRATE},
         "computed_limit_hz": limits,
         "host_alone": alone,
         "highest_sustained_hz": {k: max([r["target_hz"] for r in rows if r["sustained"]],
                                         default=None) for k, rows in results.items()},
         "rows": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
