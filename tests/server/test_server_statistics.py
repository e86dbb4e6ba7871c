"""Statistics and the stopping rule (pure), with hypothesis; the SSE broker's bounds."""

from __future__ import annotations

import asyncio
import math

from hypothesis import given
from hypothesis import strategies as st

from server import statistics as S
from server.events import Broker
from server.stopping import StoppingRule, recommend


@given(st.integers(0, 500).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_contains_the_estimate(case: tuple[int, int]) -> None:
    k, n = case
    low, high = S.wilson_interval(k, n)
    assert 0.0 <= low <= high <= 1.0
    if n:
        assert low - 1e-12 <= k / n <= high + 1e-12
        # symmetric in successes and failures
        _, fhi = S.wilson_interval(n - k, n)
        assert math.isclose(low, 1 - fhi, abs_tol=1e-12)


def test_wilson_matches_the_textbook_value() -> None:
    low, high = S.wilson_interval(8, 10)
    assert (round(low, 4), round(high, 4)) == (0.4902, 0.9433)


episodes = st.builds(
    lambda steps, human_frac, interventions, success, discarded, grasp: S.EpisodeSummary(
        round_id="r", num_steps=steps, num_human_steps=int(steps * human_frac),
        num_interventions=min(interventions, int(steps * human_frac)), success=success,
        subtasks={"grasp": grasp}, discarded=discarded),
    st.integers(1, 1000), st.floats(0, 1), st.integers(0, 20), st.none() | st.booleans(),
    st.booleans(), st.none() | st.booleans())


@given(st.lists(episodes, max_size=60))
def test_summary_invariants(eps: list[S.EpisodeSummary]) -> None:
    stats = S.summarize(eps)
    kept = [e for e in eps if not e.discarded]
    assert stats.episodes == len(kept)
    assert stats.steps == sum(e.num_steps for e in kept)
    if stats.human_step_fraction is not None:
        assert 0 <= stats.human_step_fraction <= 1
    assert stats.autonomous_success.successes <= stats.success.successes <= stats.success.n
    assert stats.intervened.n == len(kept)
    labelled_grasp = [e for e in kept if e.subtasks["grasp"] is not None]
    if kept:
        assert stats.subtasks["grasp"].n == len(labelled_grasp)


@given(st.lists(episodes, min_size=1, max_size=40), st.randoms())
def test_summary_ignores_order(eps: list[S.EpisodeSummary], rnd: object) -> None:
    shuffled = list(eps)
    rnd.shuffle(shuffled)  # type: ignore[attr-defined]
    assert S.summarize(shuffled) == S.summarize(eps)


def round_of(n: int, intervened: int, human_frac: float, wins: int | None = None
             ) -> S.Stats:
    eps = [S.EpisodeSummary("r", 100, int(100 * human_frac) if i < intervened else 0,
                            1 if i < intervened else 0,
                            None if wins is None else i < wins) for i in range(n)]
    return S.summarize(eps)


def test_stopping_rule_criteria() -> None:
    rule = StoppingRule(max_intervention_upper=0.2, intervention_rounds=2,
                        min_success_lower=0.8, no_improvement_rounds=2)
    assert not recommend(rule, []).stop
    assert not recommend(rule, [round_of(2, 0, 0)]).stop  # too few episodes
    busy = round_of(20, 15, 0.3)
    calm = round_of(40, 0, 0.0)
    assert recommend(rule, [busy, calm, calm]).criterion == "intervention"
    assert not recommend(rule, [busy, calm]).stop or \
        recommend(rule, [busy, calm]).criterion != "intervention"
    winning = round_of(50, 20, 0.1, wins=50)
    assert recommend(rule, [busy, winning]).criterion == "success"
    flat = [round_of(20, 10, 0.2), round_of(20, 10, 0.2), round_of(20, 10, 0.21)]
    rec = recommend(rule, flat)
    assert rec.criterion == "no_improvement" and "not improved" in rec.reason
    improving = [round_of(20, 10, f) for f in (0.4, 0.3, 0.2)]
    assert not recommend(rule, improving).stop


def test_broker_bounds_each_subscriber() -> None:
    async def scenario() -> list[str]:
        broker = Broker(queue_size=3, loop=asyncio.get_running_loop())
        stream = broker.stream(keepalive_s=0.05)
        assert await anext(stream) == "retry: 2000\n\n"
        pending = asyncio.ensure_future(anext(stream))  # subscribes
        await asyncio.sleep(0)
        for i in range(10):
            broker.publish("job", {"i": i})
        written = [await pending]  # what waits goes in one write
        broker.publish("job", {"i": 10})
        written.append(await anext(stream))
        await stream.aclose()
        assert broker.subscribers == set()
        return written

    # Ten events into a 3-slot queue: the slow reader learns it lost 7, then gets the rest.
    assert asyncio.run(scenario()) == ['event: lagged\ndata: {"dropped":7}\n\n' + "".join(
        f'event: job\ndata: {{"i":{i}}}\n\n' for i in (7, 8, 9)),
        'event: job\ndata: {"i":10}\n\n']
