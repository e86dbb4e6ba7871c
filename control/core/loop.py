"""Fixed-rate loop runtime with deadline accounting.

On hardware (and sim with a person in the loop) the loop sleeps to absolute deadlines of the
wall clock, spinning the last fraction of a millisecond for precision; a cycle that ends past
its deadline is an overrun and the schedule skips ahead rather than bursting to catch up.
Headless simulation runs cycles back to back (simulated time is the sim's own).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

_SPIN = 0.0003  # s before a deadline where sleeping stops and spinning starts


@dataclass(frozen=True)
class LoopMetrics:
    cycles: int
    period_s: float
    achieved_hz: float
    jitter_p50_ms: float  # |actual start − scheduled start|
    jitter_p99_ms: float
    jitter_max_ms: float
    overruns: int  # cycles whose work ended past the next deadline
    compute_mean_frac: float  # work per cycle as a fraction of the period
    compute_p99_frac: float
    compute_max_frac: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


class LoopStats:
    """Ring buffers of start lateness and compute time; cheap enough for every cycle."""

    def __init__(self, period: float, capacity: int = 120_000) -> None:
        self.period = period
        self._late = np.zeros(capacity)
        self._work = np.zeros(capacity)
        self._n = 0
        self._overruns = 0
        self._first: float | None = None
        self._last: float = 0.0

    def record(self, start: float, lateness: float, work: float, paced: bool = True) -> None:
        """``paced``: the cycle had a deadline (real time); headless cycles have none, so
        they cannot overrun."""
        i = self._n % len(self._late)
        self._late[i] = lateness
        self._work[i] = work
        self._n += 1
        if paced and work + max(lateness, 0.0) > self.period:
            self._overruns += 1
        if self._first is None:
            self._first = start
        self._last = start

    def rate(self) -> float:
        """Achieved cycles per second so far (cheap: for status reports)."""
        span = self._last - (self._first or self._last)
        return (self._n - 1) / span if span > 0 else 0.0

    def metrics(self) -> LoopMetrics:
        n = min(self._n, len(self._late))
        if n == 0:
            return LoopMetrics(0, self.period, 0.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0)
        late = np.abs(self._late[:n]) * 1e3
        work = self._work[:n] / self.period
        span = self._last - (self._first or self._last)
        hz = (self._n - 1) / span if span > 0 else 0.0
        return LoopMetrics(self._n, self.period, hz, float(np.percentile(late, 50)),
                           float(np.percentile(late, 99)), float(late.max()), self._overruns,
                           float(work.mean()), float(np.percentile(work, 99)),
                           float(work.max()))


class FixedRateLoop:
    def __init__(self, period: float, realtime: bool = True,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        if period <= 0:
            raise ValueError("loop period must be positive")
        self.period = period
        self.realtime = realtime
        self.clock = clock
        self.stats = LoopStats(period)
        self._stop = False

    def stop(self) -> None:
        self._stop = True

    def run(self, cycle: Callable[[int], bool], max_cycles: int | None = None) -> LoopMetrics:
        """Call ``cycle(k)`` once per period until it returns False, `stop()` is called or
        ``max_cycles`` have run."""
        self._stop = False
        k = 0
        deadline = self.clock()
        while not self._stop and (max_cycles is None or k < max_cycles):
            if self.realtime:
                self._wait_until(deadline)
            start = self.clock()
            keep_going = cycle(k)
            end = self.clock()
            self.stats.record(start, start - deadline if self.realtime else 0.0, end - start,
                              paced=self.realtime)
            k += 1
            deadline += self.period
            if self.realtime and end > deadline:
                # Overran: drop the missed slots instead of running cycles back to back.
                deadline += self.period * int((end - deadline) / self.period + 1)
            if not keep_going:
                break
        return self.stats.metrics()

    def _wait_until(self, deadline: float) -> None:
        while True:
            left = deadline - self.clock()
            if left <= 0:
                return
            if left > _SPIN:
                time.sleep(left - _SPIN)
