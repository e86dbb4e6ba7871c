"""When should the copilot ask for help? A doubt threshold calibrated from where operators
actually took over (HG-DAgger's doubt threshold, from recorded DAgger episodes).

Each recorded step holds the policy's doubt about the chunk it ran (`policy_doubt`, the
spread of several sampled chunks). Steps the policy drove split in two: those within
``window`` seconds before a take-over (the operator was about to step in: a request would
have been right) and the rest. The threshold is the one that best separates them (largest
recall minus false-alarm rate, Youden's J), so that a request raised above it precedes as
many take-overs as it can while bothering the operator as little as it can.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from contract.episode import Source, intervention_segments, load_episode
from learning.dataset import find_episode_dirs

DOUBT_COLUMN = "policy_doubt"


@dataclass(frozen=True)
class Calibration:
    threshold: float
    recall: float  # take-overs preceded (within the window) by a doubt above threshold
    false_alarm_rate: float  # policy steps far from any take-over with doubt above it
    takeovers: int
    policy_steps: int
    window: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def choose_threshold(before_takeover: Sequence[float], elsewhere: Sequence[float]
                     ) -> tuple[float, float, float]:
    """(threshold, recall, false-alarm rate) maximising recall − false alarms; ``before
    _takeover``: each take-over's largest doubt in its window, ``elsewhere``: the doubt of
    every other policy step."""
    hits = np.sort(np.asarray(before_takeover, float))
    quiet = np.sort(np.asarray(elsewhere, float))
    if len(hits) == 0:
        raise ValueError("no take-over with a recorded doubt: nothing to calibrate from")
    best = (float("inf"), 0.0, 0.0)
    best_j = -1.0
    # Candidates: just below each take-over's doubt (so that one is caught).
    for t in np.unique(hits):
        threshold = float(np.nextafter(t, -np.inf))
        recall = float(np.mean(hits > threshold))
        alarms = float(np.mean(quiet > threshold)) if len(quiet) else 0.0
        if recall - alarms > best_j + 1e-12:
            best_j, best = recall - alarms, (threshold, recall, alarms)
    return best


def calibrate(paths: Iterable[Path], window: float = 1.0) -> Calibration:
    """From the episodes under ``paths`` that recorded the policy's doubt."""
    before: list[float] = []
    elsewhere: list[float] = []
    policy_steps = 0
    for path in find_episode_dirs(paths):
        episode = load_episode(path)
        steps = episode.steps
        if DOUBT_COLUMN not in steps:
            continue
        doubt = steps[DOUBT_COLUMN].reshape(-1)
        source = steps["source"]
        t = steps["t"]
        policy = (source == Source.POLICY) & np.isfinite(doubt)
        policy_steps += int(policy.sum())
        starts = [start for start, _ in intervention_segments(source)]
        near = np.zeros(len(source), bool)
        for i in starts:
            span = policy & (t >= t[i] - window) & (t < t[i])
            near |= span
            if span.any():
                before.append(float(doubt[span].max()))
        elsewhere += doubt[policy & ~near].tolist()
    threshold, recall, alarms = choose_threshold(before, elsewhere)
    return Calibration(threshold, recall, alarms, len(before), policy_steps, window)
