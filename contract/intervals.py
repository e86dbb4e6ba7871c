"""Confidence intervals for success rates, shared by the server's statistics and the
simulated evaluations (pure; imports nothing heavy)."""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval: honest at small n and at 0 % / 100 %, unlike the normal one."""
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # The interval holds p; clamped to it as well, because at 0 or n successes the
    # arithmetic leaves a bound a rounding error past p (5.6e-17 for 0 of 7), which a
    # plot's error bar then refuses as negative.
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))
