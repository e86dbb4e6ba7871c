"""Min-max normalisation to [-1, 1] (Chi et al.), per dimension.

Dimensions that (almost) never vary in the data need care, or a closed-loop deviation the
demonstrations never showed is amplified into a huge input: a torso that moved 0.8 mm in
ten demonstrations turned a 1 cm sag into a normalised 26, and a task type that happened
never to be drawn into 10 000. Observations therefore pass such "flat" dimensions through
unscaled (centred only: the network sees the deviation at its physical size), while actions
squash them (whatever the network outputs there, the constant comes out)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

ACTION_MIN_RANGE = 1e-4  # an action dimension varying less than this is held constant
OBS_MIN_RANGE = 0.01  # rad or m: an observation varying less carries nothing to learn from
Flat = Literal["squash", "pass"]


@dataclass(frozen=True)
class MinMax:
    low: np.ndarray
    high: np.ndarray
    min_range: float = ACTION_MIN_RANGE  # narrower dimensions are "flat"
    flat: Flat = "squash"  # flat dimensions: scaled by min_range / 2, or passed through

    @classmethod
    def fit(cls, data: np.ndarray, min_range: float = ACTION_MIN_RANGE,
            flat: Flat = "squash") -> MinMax:
        rows = np.asarray(data, np.float64).reshape(-1, data.shape[-1])
        return cls(rows.min(axis=0), rows.max(axis=0), min_range, flat)

    @property
    def _scale(self) -> np.ndarray:
        span = self.high - self.low
        narrow = span < self.min_range
        return np.where(narrow, 1.0 if self.flat == "pass" else self.min_range / 2.0,
                        span / 2.0)

    @property
    def _centre(self) -> np.ndarray:
        return (self.high + self.low) / 2.0

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self._centre) / self._scale).astype(np.float32)

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        return y * self._scale + self._centre

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low.tolist(), "high": self.high.tolist(),
                "min_range": self.min_range, "flat": self.flat}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MinMax:
        low, high = np.asarray(d["low"], np.float64), np.asarray(d["high"], np.float64)
        if low.shape != high.shape or low.ndim != 1 or np.any(high < low):
            raise ValueError("normaliser bounds must be equal-length vectors with low <= high")
        flat = d.get("flat", "squash")
        if flat not in ("squash", "pass"):
            raise ValueError(f"unknown flat-dimension rule {flat!r}")
        # Checkpoints written before the rule was stored squashed everything below 1e-4.
        return cls(low, high, float(d.get("min_range", ACTION_MIN_RANGE)), flat)


@dataclass(frozen=True)
class Normalizer:
    obs: MinMax
    action: MinMax

    def to_dict(self) -> dict[str, Any]:
        return {"obs": self.obs.to_dict(), "action": self.action.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(MinMax.from_dict(d["obs"]), MinMax.from_dict(d["action"]))
