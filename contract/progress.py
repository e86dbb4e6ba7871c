"""A training job's pace from the curve its worker reports (the API's `curve`: step,
total, loss, val_loss, elapsed_s per point): steps per second over the last minute and
the time left. Pure; the console computes the same in `web/js/training.js`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

WINDOW_S = 60.0  # the rate over the last minute: a slow start does not linger in it


@dataclass(frozen=True)
class Pace:
    step: int
    total: int
    steps_per_s: float
    seconds_left: float
    loss: float

    def describe(self) -> str:
        rate = f"{self.steps_per_s:.2f}" if self.steps_per_s < 10 else f"{self.steps_per_s:.0f}"
        return (f"step {self.step}/{self.total} · loss {self.loss:.4f} · {rate} steps/s · "
                f"{duration(self.seconds_left)} left")


def pace(curve: Sequence[Mapping[str, Any]]) -> Pace | None:
    """None until two points with time and steps between them."""
    if len(curve) < 2:
        return None
    last = curve[-1]
    window = [p for p in curve if p["elapsed_s"] >= last["elapsed_s"] - WINDOW_S]
    first = window[0] if len(window) >= 2 else curve[-2]
    seconds = last["elapsed_s"] - first["elapsed_s"]
    steps = last["step"] - first["step"]
    if seconds <= 0 or steps <= 0:
        return None
    rate = steps / seconds
    return Pace(int(last["step"]), int(last["total"]), rate,
                (last["total"] - last["step"]) / rate, float(last["loss"]))


def text_bar(fraction: float, width: int = 20) -> str:
    """A progress bar in plain text, for lines that go through a pipe (`up` prefixes its
    children's output, where a live terminal bar cannot draw): ``[#######.............]``."""
    done = round(min(max(fraction, 0.0), 1.0) * width)
    return "[" + "#" * done + "." * (width - done) + "]"


def duration(seconds: float) -> str:
    if seconds < 90:
        return f"{round(seconds)} s"
    if seconds < 5400:
        return f"{round(seconds / 60)} min"
    return f"{seconds / 3600:.1f} h"
