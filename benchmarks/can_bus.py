"""The full bimanual joint cycle on CAN: 4 buses × 8 MIT motors (two arms, two leaders)
against the motor emulators, at the highest rate it sustains.

Each cycle does what the control core does on its joint groups (control/core/controller.py,
control.hardware.backend.JointGroup): it reads the replies to the previous cycle's
commands, then sends all 32 new commands, 8 per bus and a frame per bus in turn
(control.hardware.bus.write_buses), so the four buses work in parallel and the replies
travel while the loop sleeps. A cycle in that order costs the host's time before its first
send *plus* the bus's. Pipelined buses (``pipelined = true`` in the robot config) send the
previous cycle's commands first thing in the read and close the exchange before them from
the replies that came before that send: the bus works while the host computes, and a cycle
costs the longer of the two, for one cycle more between a reading and its command.

The emulators' 1 Mbit/s timing model serializes every command and reply at its frame's bit
time from the moment the host sent it, so a reply comes no earlier than on real hardware.
They run in a process of their own on unixcan (control.hardware.unixcan: socketcan's frames
over Unix datagrams, a system call per frame as on socketcan), served by one thread
(EmulatorGroup), as the motors are hardware of their own; and, for comparison, as threads of
this process on python-can's ``virtual`` bus, where they take the interpreter from the loop.

Baselines, same run: the computed bus limit (DESIGN §6: 206–250 µs per motor per cycle, here
with the 8-byte replies the emulators send), the same cycles with the timing model off
(what host and emulators allow without the bus), and "host alone": the host's side of the
cycle with no emulator at all (the replies are queued between cycles, outside the timed
part), its CPU split into the transport (sends and receives, timed on their own) and the
project's code (packing, decoding, matching, bookkeeping), on unixcan through the socket
path (control.hardware.canframe) against python-can's Message API on the same socket, and
on virtual.

A rate counts as sustained when the loop achieves 98 % of it and at most 0.1 % of the
replies are missing. "host CPU" is the loop thread's own CPU time per cycle, as against the
wall time a cycle takes waiting for the bus; "emulators CPU" is what the emulator threads
spent per cycle, in their process or in this one.

Usage: python benchmarks/can_bus.py [--seconds 3] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import platform
import select
import time
import uuid
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path

import can
import numpy as np
from can.interfaces.socketcan.socketcan import build_can_frame, capture_message
from rich.console import Console
from rich.table import Table

from control.core.devices import MotorCommand
from control.core.loop import FixedRateLoop
from control.hardware.bus import MitMotorBus, MotorSpec, flush_buses, write_buses
from control.hardware.emulator import EmulatedMotor, EmulatorGroup, MotorEmulator
from control.hardware.mit import MotorReply, frame_bits, model_named, pack_reply
from control.hardware.unixcan import UnixCanBus

BUSES = ("left_arm", "right_arm", "left_leader", "right_leader")
MODELS = ["qdd_20nm_9to1"] * 2 + ["qdd_12nm_40to1"] * 2 + ["qdd_3nm_10to1"] * 4
BITRATE = 1_000_000
REPLY_BYTES = 8
RATES = (700, 630, 560, 500, 460, 430, 400, 375, 350, 325, 300, 250, 200, 150, 100)
COMMAND = MotorCommand.pd(np.zeros(8), kp=np.full(8, 5.0), kd=np.full(8, 0.2))


def bus_limit_hz(motors: int, worst_case_stuffing: bool) -> float:
    per_motor = (frame_bits(8, worst_case_stuffing)
                 + frame_bits(REPLY_BYTES, worst_case_stuffing)) / BITRATE
    return 1.0 / (motors * per_motor)


def host_cycle(buses: list[MitMotorBus], k: int) -> float:
    """What the control core does on the buses each cycle (control.hardware.backend's
    JointGroup): read the replies to the last cycle's commands, then send the next ones, a
    frame per bus in turn; pipelined buses send the last cycle's commands first thing in
    the read, and keep the new ones for the next. Its CPU seconds."""
    t0 = time.thread_time()
    if k > 0:
        flush_buses(buses)
        for b in buses:
            if not b.pipelined:
                b.read()
    write_buses([(b, COMMAND) for b in buses])
    return time.thread_time() - t0


def make_emulators(tag: str, timing: bool, interface: str,
                   bus_options: dict[str, str] | None = None) -> list[MotorEmulator]:
    return [MotorEmulator(f"{name}-{tag}", [EmulatedMotor(i + 1, model_named(m))
                                            for i, m in enumerate(MODELS)],
                          interface=interface, bitrate=BITRATE if timing else None,
                          bus_options=bus_options) for name in BUSES]


def serve_emulators(tag: str, timing: bool, conn: Connection) -> None:
    """The four buses' emulators in a process of their own, on unixcan, as real motors are
    hardware of their own: started, then stopped when the host says so, answering with the
    CPU seconds their threads spent."""
    # Firmware answers in bounded time; given real-time priority where the system allows,
    # the emulators' wake-ups do not add the scheduler's latency to the motors'.
    realtime = False
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        realtime = True
    group = EmulatorGroup(make_emulators(tag, timing, "unixcan", {"node": "device"}))
    group.start()
    conn.send(("ready", realtime))
    conn.recv()
    cpu = group.cpu_seconds()
    group.stop()
    conn.send(cpu)


class EmulatorProcess:
    """serve_emulators in a forked process (forked, so that the benchmark loaded by path,
    as the smoke test loads it, needs no importable module name)."""

    def __init__(self, tag: str, timing: bool) -> None:
        self._conn, child = mp.get_context("fork").Pipe()
        self._process = mp.get_context("fork").Process(
            target=serve_emulators, args=(tag, timing, child), daemon=True)
        self._process.start()
        if not self._conn.poll(30.0):
            self._process.kill()
            raise RuntimeError("the emulator process did not start")
        _, self.realtime = self._conn.recv()

    def stop(self) -> float:
        """Stops the emulators; the CPU seconds they spent."""
        self._conn.send("stop")
        cpu = float(self._conn.recv()) if self._conn.poll(10.0) else float("nan")
        self._process.join(timeout=5.0)
        return cpu


def run_rate(rate: float, seconds: float, timing: bool, interface: str = "virtual",
             pipelined: bool = False) -> dict[str, float]:
    """One rate. On ``virtual`` the emulators are threads of this process; on ``unixcan``
    they run in a process of their own and the host's loop has this one to itself."""
    tag = uuid.uuid4().hex[:8]
    emulators: list[MotorEmulator] = []
    far: EmulatorProcess | None = None
    if interface == "virtual":
        emulators = make_emulators(tag, timing, interface)
        for e in emulators:
            e.start()
    else:
        far = EmulatorProcess(tag, timing)
    emulator_cpu = float("nan")
    buses: list[MitMotorBus] = []
    try:
        # The deadline: a period, so that a reply that needs longer than the bus allows at
        # this rate is counted late (or missing) rather than stalling the loop.
        buses = [MitMotorBus(f"{name}-{tag}", interface,
                             [MotorSpec(i + 1, m, f"{name}_{i + 1}")
                              for i, m in enumerate(MODELS)],
                             reply_timeout=1.0 / rate, enable_timeout=0.2, pipelined=pipelined)
                 for name in BUSES]
        for b in buses:
            b.enable()
        cpu = np.zeros(int(seconds * rate) + 1)

        def cycle(k: int) -> bool:
            cpu[k] = host_cycle(buses, k)
            return True

        loop = FixedRateLoop(1.0 / rate, realtime=True)
        m = loop.run(cycle, max_cycles=len(cpu))
        flush_buses(buses)  # a pipelined bus's last commands out,
        time.sleep(2.0 / rate)  # and every last reply in before the count
        for b in buses:
            b.read()
        replies = sum(b.stats.cycles for b in buses) * 8
        missing = sum(b.stats.missing for b in buses)
        late = sum(b.stats.late for b in buses)
        if emulators:
            emulator_cpu = sum(e.cpu_seconds() for e in emulators)
    finally:
        for b in buses:
            b.disable()
            b.close()
        for e in emulators:
            e.stop()
        if far is not None:
            emulator_cpu = far.stop()
    return {"target_hz": rate, "achieved_hz": m.achieved_hz,
            "sustained": m.achieved_hz >= 0.98 * rate and missing <= 1e-3 * replies,
            "jitter_p99_ms": m.jitter_p99_ms, "overruns": m.overruns,
            "cycle_wall_mean_ms": 1e3 * m.compute_mean_frac * m.period_s,
            "host_cpu_mean_us": 1e6 * float(cpu.mean()),
            "host_cpu_p99_us": 1e6 * float(np.percentile(cpu, 99)),
            "emulators_cpu_us": 1e6 * emulator_cpu / max(1, m.cycles),
            "emulators_realtime": None if far is None else far.realtime,
            "replies": replies, "missing": missing, "late": late}


class SocketcanPerFrame(can.BusABC):
    """python-can's socketcan interface's per-frame code (``SocketcanBus.send`` and
    ``_recv_internal``: its frame builder, a ``select``, its capture) over a unixcan socket:
    what a frame costs the host on socketcan through python-can's ``Message`` API, the
    baseline for the socket path of control.hardware.canframe."""

    def __init__(self, bus: UnixCanBus) -> None:
        self._unixcan, self._socket = bus, bus.socket
        bus.link.reach()
        super().__init__(channel=bus.channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._socket.send(build_can_frame(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not select.select([self._socket], [], [], timeout)[0]:
            return None, False
        return capture_message(self._socket), False

    def shutdown(self) -> None:
        super().shutdown()
        self._unixcan.shutdown()


def host_alone(cycles: int, interface: str, socketcan_code: bool = False
               ) -> dict[str, float]:
    """The host's side of the cycle, with no emulator thread: far-side buses in this thread
    queue each cycle's replies between cycles, outside the timed part. ``socketcan_code``:
    on unixcan, the frames go through python-can's socketcan code (SocketcanPerFrame)
    instead of the socket path."""
    tag = uuid.uuid4().hex[:8]
    specs = [MotorSpec(i + 1, m, f"motor_{i + 1}") for i, m in enumerate(MODELS)]
    options = {"node": "device"} if interface == "unixcan" else {}
    # The far side first, so that a unixcan host finds it when it opens.
    far = [can.Bus(channel=f"{name}-{tag}", interface=interface, **options) for name in BUSES]
    wrap = (lambda bus: SocketcanPerFrame(bus)) if socketcan_code else None
    # The replies are queued before each read, so the deadline never makes it wait; a long
    # one keeps a loaded machine (the far side's sends) from counting them late.
    buses = [MitMotorBus(f"{name}-{tag}", interface, specs, reply_timeout=1.0, wrap_bus=wrap)
             for name in BUSES]
    replies = [can.Message(arbitration_id=0, is_extended_id=False, data=pack_reply(
        MotorReply(s.motor_id, 0.1, 0.0, 0.0, 40), model_named(str(s.model)))) for s in specs]

    def answer(f: can.BusABC) -> None:
        while f.recv(0.0) is not None:
            pass
        for r in replies:
            f.send(r)

    cpu = np.zeros(cycles)
    try:
        for k in range(cycles):
            cpu[k] = host_cycle(buses, k)
            for f in far:
                answer(f)
        missing = sum(b.stats.missing for b in buses)
        # The transport's share, timed on its own: a bus's eight commands sent and its
        # eight replies received, the way the bus sends and receives them.
        link, frame, transport = buses[0]._link, bytes(8), 0.0
        for _ in range(cycles):
            t0 = time.thread_time()
            for r in replies:
                link.send(r.data[0], frame)
            t1 = time.thread_time()
            answer(far[0])
            t2 = time.thread_time()
            for _ in replies:
                link.recv(0.0)
            transport += time.thread_time() - t2 + t1 - t0
        transport *= len(BUSES) / cycles
    finally:
        for b in buses:
            b.close()
        for f in far:
            f.shutdown()
    mean = float(cpu[1:].mean())
    return {"interface": interface, "via": "python-can socketcan code" if socketcan_code
            else type(buses[0]._link).__name__, "cycles": cycles,
            "host_cpu_mean_us": 1e6 * mean,
            "host_cpu_p99_us": 1e6 * float(np.percentile(cpu[1:], 99)),
            "transport_us": 1e6 * transport, "own_code_us": 1e6 * (mean - transport),
            "rate_limit_hz": 1.0 / mean, "missing": missing}


def sweep(seconds: float, timing: bool, interface: str, pipelined: bool,
          report: Callable[[str], None]) -> list[dict[str, float]]:
    """Rates from the top down until one is sustained (the ones above show why not); a line
    per rate to ``report`` as it ends (no live display: its refresh thread would take the
    interpreter from the loop being measured)."""
    rows = []
    for rate in RATES:
        rows.append(run_rate(rate, seconds, timing, interface, pipelined))
        r = rows[-1]
        report(f"  {rate:4d} Hz: achieved {r['achieved_hz']:.1f}, missing "
               f"{r['missing']}/{r['replies']}{', sustained' if r['sustained'] else ''}")
        if rows[-1]["sustained"]:
            break
    return rows


# name -> (timing model on, interface, pipelined): the emulators in a process of their own on
# unixcan, as the motors are hardware of their own, or threads of this process on virtual.
SWEEPS = {
    "pipelined, timing on, emulators in their own process (unixcan)": (True, "unixcan", True),
    "in order, timing on, emulators in their own process (unixcan)": (True, "unixcan", False),
    "pipelined, timing on, emulators in this process (virtual)": (True, "virtual", True),
    "in order, timing on, emulators in this process (virtual)": (True, "virtual", False),
    "pipelined, timing off (baseline), own process (unixcan)": (False, "unixcan", True),
    "in order, timing off (baseline), own process (unixcan)": (False, "unixcan", False),
}
# name -> (interface, through python-can's socketcan code)
HOST_ALONE = {
    "unixcan, socket path": ("unixcan", False),
    "unixcan, python-can's socketcan code (baseline)": ("unixcan", True),
    "virtual": ("virtual", False),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per rate")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    limits = {"nominal": bus_limit_hz(8, False), "worst-case stuffing": bus_limit_hz(8, True)}
    console = Console(width=190)
    results = {}
    for name, (timing, interface, pipelined) in SWEEPS.items():
        console.print(f"{name}:")
        results[name] = sweep(args.seconds, timing, interface, pipelined, console.print)
    console.print("host alone ...")
    alone = {name: host_alone(int(500 * args.seconds), interface, via)
             for name, (interface, via) in HOST_ALONE.items()}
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
    table = Table(title="the host alone (no emulator in the process): CPU per cycle")
    for col in ("path", "mean µs", "p99 µs", "transport µs", "project's code µs",
                "rate limit Hz"):
        table.add_column(col, justify="left" if col == "path" else "right")
    for name, a in alone.items():
        table.add_row(name, f"{a['host_cpu_mean_us']:.0f}", f"{a['host_cpu_p99_us']:.0f}",
                      f"{a['transport_us']:.0f}", f"{a['own_code_us']:.0f}",
                      f"{a['rate_limit_hz']:.0f}")
    console.print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "can_bus.json").write_text(json.dumps(
        {"meta": {"machine": platform.machine(), "cpus": os.cpu_count(),
                  "python": platform.python_version(), "seconds_per_rate": args.seconds,
                  "buses": len(BUSES), "motors_per_bus": 8, "bitrate": BITRATE,
                  "emulator_process_realtime": any(
                      r["emulators_realtime"] for rows in results.values() for r in rows)},
         "computed_limit_hz": limits,
         "host_alone": alone,
         "highest_sustained_hz": {k: max([r["target_hz"] for r in rows if r["sustained"]],
                                         default=None) for k, rows in results.items()},
         "rows": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
