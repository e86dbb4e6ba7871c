"""The 3D view's operator logins (contract.view_token): a token opens one robot's view for
one operator until it expires, and nothing else opens it."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from contract.view_token import ViewGrant, ViewTokenError, issue, new_key, verify

KEY = new_key()
names = st.text(min_size=1, max_size=40)
times = st.floats(min_value=0, max_value=4e9, allow_nan=False)


@given(robot=names, operator=names, expires=times)
def test_a_token_carries_its_grant(robot: str, operator: str, expires: float) -> None:
    token = issue(KEY, ViewGrant(robot, operator, expires))
    assert token.isascii() and "/" not in token and "?" not in token  # goes in a URL path
    grant = verify(KEY, robot, token, now=expires - 1.0)
    assert (grant.robot_id, grant.operator) == (robot, operator)
    assert grant.expires_at == pytest.approx(expires, abs=1e-3)


@given(robot=names, expires=times)
def test_an_expired_token_grants_nothing(robot: str, expires: float) -> None:
    token = issue(KEY, ViewGrant(robot, "ada", expires))
    with pytest.raises(ViewTokenError, match="expired"):
        verify(KEY, robot, token, now=expires + 0.01)


def test_another_robots_token_or_key_grants_nothing() -> None:
    token = issue(KEY, ViewGrant("robot-a", "ada", 100.0))
    with pytest.raises(ViewTokenError, match="for robot robot-a, not robot-b"):
        verify(KEY, "robot-b", token, now=0.0)
    with pytest.raises(ViewTokenError, match="not signed with this robot's key"):
        verify(new_key(), "robot-a", token, now=0.0)


@given(position=st.integers(min_value=0), replacement=st.characters(codec="ascii"))
def test_an_altered_token_grants_nothing(position: int, replacement: str) -> None:
    token = issue(KEY, ViewGrant("robot-a", "ada", 1e9))
    i = position % len(token)
    altered = token[:i] + replacement + token[i + 1:]
    if altered == token:
        return
    with pytest.raises(ViewTokenError):
        verify(KEY, "robot-a", altered, now=0.0)


@given(st.text(max_size=200))
def test_any_text_is_refused_with_a_reason_not_a_crash(text: str) -> None:
    with pytest.raises(ViewTokenError):
        verify(KEY, "robot-a", text, now=0.0)
