"""Min-max normalisation to [-1, 1] (Chi et al.), per dimension."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Dimensions that never vary in the data (an unused gripper, a fixed object flag) map to 0
# instead of dividing by zero.
_MIN_RANGE = 1e-4


@dataclass(frozen=True)
class MinMax:
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> MinMax:
        flat = np.asarray(data, np.float64).reshape(-1, data.shape[-1])
        return cls(flat.min(axis=0), flat.max(axis=0))

    @property
    def _scale(self) -> np.ndarray:
        return np.maximum(self.high - self.low, _MIN_RANGE) / 2.0

    @property
    def _centre(self) -> np.ndarray:
        return (self.high + self.low) / 2.0

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self._centre) / self._scale).astype(np.float32)

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        return y * self._scale + self._centre

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MinMax:
        low, high = np.asarray(d["low"], np.float64), np.asarray(d["high"], np.float64)
        if low.shape != high.shape or low.ndim != 1 or np.any(high < low):
            raise ValueError("normaliser bounds must be equal-length vectors with low <= high")
        return cls(low, high)


@dataclass(frozen=True)
class Normalizer:
    obs: MinMax
    action: MinMax

    def to_dict(self) -> dict[str, Any]:
        return {"obs": self.obs.to_dict(), "action": self.action.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(MinMax.from_dict(d["obs"]), MinMax.from_dict(d["action"]))
