"""A policy's doubt measured against its own recent doubt (pure).

A help threshold in radians is a property of the checkpoint it was calibrated on: the same
threshold that raised 7 % false alarms on one seed's policies raised 18–31 % on another's,
whose chunks scatter more everywhere (docs/experiments.md, "Help requests an operator can
trust"). Within one policy's steps the signals still rank well. So the yardstick here is
the policy's own: the median of its last `size` doubts, which needs no labels and is there
from the policy's first minute of driving.
"""

from __future__ import annotations

import math

import numpy as np

REFERENCE_SIZE = 1000  # doubts: at one a control step, the policy's last 50 s of driving
LEAST_REFERENCE = 100  # before this many, no yardstick (5 s of driving)


class OwnScale:
    """The running median of the last ``size`` values added: ``ratio(x)`` is ``x`` over it,
    NaN while fewer than ``least`` values are in (or where the median is not positive)."""

    def __init__(self, size: int = REFERENCE_SIZE, least: int = LEAST_REFERENCE) -> None:
        if not 1 <= least <= size:
            raise ValueError(f"own scale needs 1 <= least <= size, got least {least}, "
                             f"size {size}")
        self.size, self.least = size, least
        self._values = np.empty(size)
        self._count = 0  # values ever added; the ring holds the last min(count, size)

    @property
    def count(self) -> int:
        return min(self._count, self.size)

    def median(self) -> float:
        if self.count < self.least:
            return math.nan
        return float(np.median(self._values[:self.count]))

    def ratio(self, value: float) -> float:
        median = self.median()
        if not math.isfinite(value) or not median > 0:
            return math.nan
        return value / median

    def add(self, value: float) -> None:
        """A finite value joins the reference (NaN, a step without a doubt, does not)."""
        if math.isfinite(value):
            self._values[self._count % self.size] = value
            self._count += 1

    def ratios(self, values: np.ndarray) -> np.ndarray:
        """Each value over the median of those before it, adding each after: how a stream
        of doubts is scored live, for offline replay."""
        out = np.full(len(values), np.nan)
        for i, v in enumerate(np.asarray(values, float)):
            out[i] = self.ratio(v)
            self.add(v)
        return out
