"""The Wilson interval that every success rate is reported with (contract.intervals)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from contract.intervals import wilson_interval


@st.composite
def counts(draw: st.DrawFn) -> tuple[int, int]:
    n = draw(st.integers(min_value=1, max_value=100_000))
    return draw(st.integers(min_value=0, max_value=n)), n


@given(counts())
def test_the_interval_holds_the_rate_exactly_and_stays_in_the_unit_interval(
        kn: tuple[int, int]) -> None:
    # A plot draws rate - low and high - rate as error bars: neither may come out negative,
    # not even by a rounding error (0 of 50 once gave a low bound of 6.9e-18).
    k, n = kn
    low, high = wilson_interval(k, n)
    assert 0.0 <= low <= k / n <= high <= 1.0


@given(counts())
def test_the_interval_narrows_as_the_trials_grow(kn: tuple[int, int]) -> None:
    k, n = kn
    low, high = wilson_interval(k, n)
    low10, high10 = wilson_interval(10 * k, 10 * n)
    assert high10 - low10 < high - low


def test_known_values() -> None:
    # 0 of 50 and 50 of 50: the one-sided 95 % bounds every table here quotes.
    assert wilson_interval(0, 50) == (0.0, pytest.approx(0.0713, abs=1e-4))
    assert wilson_interval(50, 50) == (pytest.approx(0.9287, abs=1e-4), 1.0)
    low, high = wilson_interval(14, 50)  # 28 %
    assert (low, high) == (pytest.approx(0.175, abs=1e-3), pytest.approx(0.417, abs=1e-3))
    assert wilson_interval(0, 0) == (0.0, 1.0)  # nothing measured: nothing known


@pytest.mark.parametrize("k, n", [(-1, 5), (6, 5), (1, 0)])
def test_impossible_counts_are_refused(k: int, n: int) -> None:
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(k, n)

