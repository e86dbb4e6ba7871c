"""The one shaping step every mode's follower target goes through (control.core.command.shape):
properties over random targets, limits and speeds."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from control.core.command import Blend, shape

N = 5
finite = st.floats(-10.0, 10.0, allow_nan=False)
vectors = arrays(np.float64, N, elements=finite)
steps = arrays(np.float64, N, elements=st.floats(0.0, 1.0))


@st.composite
def limits(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    a, b = draw(vectors), draw(vectors)
    return np.minimum(a, b), np.maximum(a, b)


@given(vectors, vectors, vectors, limits(), steps)
def test_the_target_moves_at_most_a_step_toward_the_clamped_target(
        wanted: np.ndarray, velocity: np.ndarray, last: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray], step: np.ndarray) -> None:
    lower, upper = bounds
    target, v = shape(wanted, velocity, last, lower, upper, step)
    assert np.all(np.abs(target - last) <= step + 1e-12)
    clamped = np.clip(wanted, lower, upper)
    # Toward the clamped target, never past it.
    assert np.all(np.abs(clamped - target) <= np.abs(clamped - last) + 1e-12)
    reached = np.abs(clamped - last) <= step
    np.testing.assert_allclose(target[reached], clamped[reached], atol=1e-12)
    # Feed-forward only where the target is what was wanted.
    free = np.abs(target - wanted) <= 1e-12
    np.testing.assert_array_equal(v[~free], 0.0)
    np.testing.assert_array_equal(v[free], velocity[free])


@given(vectors, limits(), steps, st.data())
def test_from_inside_the_limits_the_target_stays_inside(
        wanted: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], step: np.ndarray,
        data: st.DataObject) -> None:
    lower, upper = bounds
    last = lower + (upper - lower) * data.draw(arrays(np.float64, N,
                                                      elements=st.floats(0.0, 1.0)))
    target, _ = shape(wanted, np.zeros(N), last, lower, upper, step)
    assert np.all(target >= lower - 1e-12) and np.all(target <= upper + 1e-12)


@given(vectors, vectors, vectors, st.floats(0.0, 1.0))
def test_a_hand_over_blends_from_the_old_target_and_scales_the_feed_forward(
        wanted: np.ndarray, velocity: np.ndarray, origin: np.ndarray, w: float) -> None:
    wide = np.full(N, 1e3)
    target, v = shape(wanted, velocity, wanted, -wide, wide, np.full(N, 1e3), w, origin)
    np.testing.assert_allclose(target, w * origin + (1 - w) * wanted, atol=1e-9)
    np.testing.assert_allclose(v, velocity * (1 - w) if w > 0 else velocity, atol=1e-12)


def test_a_blend_weight_falls_from_one_to_zero_over_its_duration() -> None:
    blend = Blend(np.zeros(N), start=2.0, duration=0.1)
    assert blend.weight(2.0) == 1.0
    assert abs(blend.weight(2.05) - 0.5) < 1e-9
    assert blend.weight(2.1) == 0.0 and blend.weight(5.0) == 0.0
    assert Blend(np.zeros(N), 0.0, 0.0).weight(0.0) == 0.0  # no hand-over time: at once
