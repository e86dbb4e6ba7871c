"""A training job's pace from its reported curve (contract.progress)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from contract.progress import duration, pace, text_bar


def point(step: int, elapsed: float, total: int = 1000, loss: float = 0.5) -> dict[str, object]:
    return {"step": step, "total": total, "loss": loss, "val_loss": None, "elapsed_s": elapsed}


def test_no_pace_until_two_points_apart() -> None:
    assert pace([]) is None
    assert pace([point(1, 0.0)]) is None
    assert pace([point(1, 1.0), point(1, 1.0)]) is None  # no time, no steps between them


def test_the_rate_is_over_the_last_minute_not_the_slow_start() -> None:
    # 100 s of loading for 10 steps, then 4 steps/s for 2 minutes.
    curve = [point(0, 0.0), point(10, 100.0)]
    curve += [point(10 + 4 * t, 100.0 + t) for t in range(1, 121)]
    p = pace(curve)
    assert p is not None
    assert p.steps_per_s == pytest.approx(4.0)
    assert p.step == 490 and p.seconds_left == pytest.approx(510 / 4.0)
    assert p.describe() == "step 490/1000 · loss 0.5000 · 4.00 steps/s · 2 min left"


@given(st.floats(0, 1e6, allow_nan=False))
def test_durations_read_as_a_person_would_say_them(seconds: float) -> None:
    text = duration(seconds)
    assert text.endswith((" s", " min", " h"))
    assert float(text.split()[0]) >= 0


@given(st.floats(-1, 2, allow_nan=False), st.integers(1, 60))
def test_a_text_bar_fills_with_the_fraction_done_and_keeps_its_width(fraction: float,
                                                                     width: int) -> None:
    bar = text_bar(fraction, width)
    assert len(bar) == width + 2 and bar[0] == "[" and bar[-1] == "]"
    filled = bar.count("#")
    assert abs(filled - min(max(fraction, 0), 1) * width) <= 0.5
    assert bar[1:1 + filled] == "#" * filled  # filled from the left


def test_a_text_bar_is_empty_at_the_start_and_full_at_the_end() -> None:
    assert text_bar(0.0, 4) == "[....]" and text_bar(1.0, 4) == "[####]"
    assert text_bar(0.5, 4) == "[##..]"
