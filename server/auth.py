"""API tokens: random secrets shown once, stored as sha256 digests."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable
from datetime import datetime
from typing import Generic, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from server.models import ApiToken, Operator, Role

TOKEN_PREFIX = "rcp_"


def hash_token(token: str) -> str:
    # A fast hash suffices: the secret has 256 random bits, so there is nothing to brute-force.
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def create_token(session: Session, role: Role, name: str, operator_name: str | None = None,
                 ) -> tuple[ApiToken, str]:
    """Adds a token (caller commits); returns it with its secret, which is not stored."""
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    operator = None
    if operator_name is not None:
        operator = session.scalar(select(Operator).where(Operator.name == operator_name))
        if operator is None:
            operator = Operator(name=operator_name)
            session.add(operator)
    token = ApiToken(name=name, role=role, token_hash=hash_token(secret), operator=operator)
    session.add(token)
    session.flush()
    return token, secret


def find_token(session: Session, secret: str) -> ApiToken | None:
    if not secret.startswith(TOKEN_PREFIX):
        return None
    digest = hash_token(secret)
    # The operator with it: its name is the caller's, and a lazy load would cost a query.
    token = session.scalar(select(ApiToken).options(joinedload(ApiToken.operator))
                           .where(ApiToken.token_hash == digest, ApiToken.revoked_at.is_(None)))
    # The index lookup already matched; compare again in constant time so the match itself
    # never depends on a short-circuiting string comparison.
    if token is None or not hmac.compare_digest(token.token_hash, digest):
        return None
    return token


def has_admin(session: Session) -> bool:
    return session.scalar(select(ApiToken.id).where(ApiToken.role == Role.ADMIN,
                                                    ApiToken.revoked_at.is_(None)).limit(1)
                          ) is not None


def active_admins(session: Session) -> int:
    """Admin tokens not revoked, their rows locked until the transaction ends (PostgreSQL:
    two admins revoking each other at once are counted one after the other)."""
    return len(session.scalars(select(ApiToken.id).where(
        ApiToken.role == Role.ADMIN, ApiToken.revoked_at.is_(None)).with_for_update()).all())


def revoke(token: ApiToken, now: datetime) -> None:
    token.revoked_at = now


T = TypeVar("T")


class TokenCache(Generic[T]):
    """Valid tokens found recently, by their digest, so that a robot's twenty requests a
    second do not each look its token up in the database. A token revoked through this
    server process is forgotten at once (``forget``); one revoked behind its back (by
    another server process, or in the database itself) is refused within ``ttl``
    seconds. Unknown tokens are never cached: they go to the login limiter every time.
    ``ttl`` 0 caches nothing."""

    def __init__(self, ttl: float, max_entries: int = 10_000,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl, self.max_entries, self._clock = ttl, max_entries, clock
        self._found: dict[str, tuple[float, str, T]] = {}  # digest: (until, token id, value)
        self._lock = threading.Lock()  # sync routes run on a thread pool

    def get(self, digest: str) -> T | None:
        entry = self._found.get(digest)
        if entry is None:
            return None
        if entry[0] <= self._clock():
            with self._lock:
                self._found.pop(digest, None)
            return None
        return entry[2]

    def put(self, digest: str, token_id: str, value: T) -> None:
        if self.ttl <= 0:
            return
        with self._lock:
            if len(self._found) >= self.max_entries:  # bounded: forget the oldest half
                for key in list(self._found)[: self.max_entries // 2]:
                    del self._found[key]
            self._found[digest] = (self._clock() + self.ttl, token_id, value)

    def forget(self, token_id: str) -> None:
        with self._lock:
            for key in [k for k, (_, tid, _) in self._found.items() if tid == token_id]:
                del self._found[key]
