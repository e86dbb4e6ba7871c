"""The failed-login limiter as pure logic: the window and bounded memory."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from server.ratelimit import LoginLimiter


def test_lock_out_lasts_until_the_window_forgets_the_failures() -> None:
    limiter = LoginLimiter(max_failures=3, window_s=10)
    for t in (0.0, 1.0, 2.0):
        assert limiter.retry_after("a", t) == 0
        limiter.failed("a", t)
    assert limiter.retry_after("a", 2.5) == 7.5  # the first failure ages out at 10
    assert limiter.retry_after("b", 2.5) == 0  # other addresses are not affected
    assert limiter.retry_after("a", 10.0) == 0


def test_memory_stays_bounded_under_a_flood_of_addresses() -> None:
    limiter = LoginLimiter(max_failures=2, window_s=60, max_addresses=100)
    for i in range(10_000):
        limiter.failed(f"10.0.{i // 256}.{i % 256}", i * 1e-3)
    assert len(limiter._addresses) <= 100


@given(st.lists(st.floats(0, 1000, allow_nan=False), max_size=60).map(sorted),
       st.integers(1, 5), st.floats(0.5, 100))
def test_never_more_than_max_failures_in_any_window(times: list[float], limit: int,
                                                    window: float) -> None:
    """Replaying attempts that stop at a 429: no window holds more than `limit` failures."""
    limiter = LoginLimiter(max_failures=limit, window_s=window)
    admitted: list[float] = []
    for t in times:
        if limiter.retry_after("a", t) == 0:
            limiter.failed("a", t)
            admitted.append(t)
    for t in admitted:
        assert sum(1 for u in admitted if t - window < u <= t) <= limit
