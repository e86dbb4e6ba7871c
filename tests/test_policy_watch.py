"""What the operator is told about a driving policy: each message once per spell."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from control.core.policy_watch import PolicyWatch
from control.policy.runner import ProposalStatus


def test_a_fallback_is_reported_once_per_spell_and_again_after_recovery() -> None:
    w = PolicyWatch(None)
    first = w.fallback(True, ProposalStatus.LATE, "")
    assert first is not None and "no fresh action chunk" in first
    assert w.fallback(True, ProposalStatus.LATE, "") is None  # the same spell
    invalid = w.fallback(True, ProposalStatus.INVALID, "chunk has NaN")
    assert invalid is not None and "chunk has NaN" in invalid  # a new cause is news
    assert w.fallback(True, ProposalStatus.OK, "") is None
    assert w.fallback(True, ProposalStatus.INVALID, "chunk has NaN") is not None


def test_no_fallback_is_reported_while_the_policy_does_not_drive() -> None:
    w = PolicyWatch(None)
    assert w.fallback(False, ProposalStatus.LATE, "") is None
    assert w.fallback(False, ProposalStatus.INVALID, "x") is None


def test_help_is_asked_once_per_crossing_while_driving() -> None:
    w = PolicyWatch(0.1)
    assert w.help(0.0, True, 0.05) is None
    message = w.help(0.1, True, 0.2, "left")
    # It says which arm, and how unsure against the threshold.
    assert message == ("the policy is unsure of the left arm (doubt 0.200 rad, 2.0× the help "
                       "threshold 0.100): take over?") and w.help_requested
    assert w.help(0.2, True, 0.3) is None  # the request stands
    assert w.help(0.3, False, 0.3) is None and not w.help_requested  # a person took over
    assert w.help(0.4, True, 0.3) is not None
    assert w.help_requests == [0.1, 0.4]


@given(st.lists(st.tuples(st.booleans(), st.one_of(st.just(math.nan),
                                                    st.floats(0, 1, allow_nan=False))),
                max_size=40))
def test_help_never_asks_without_a_threshold_or_a_doubt(steps: list[tuple[bool, float]]
                                                        ) -> None:
    never = PolicyWatch(None)
    some = PolicyWatch(0.5)
    for k, (driving, doubt) in enumerate(steps):
        assert never.help(k, driving, doubt) is None
        asked = some.help(k, driving, doubt)
        if asked is not None:
            assert driving and doubt > 0.5
        if math.isnan(doubt) or not driving:
            assert not some.help_requested
    assert never.help_requests == []
