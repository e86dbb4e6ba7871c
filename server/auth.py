"""API tokens: random secrets shown once, stored as sha256 digests."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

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
    token = session.scalar(select(ApiToken).where(ApiToken.token_hash == digest,
                                                  ApiToken.revoked_at.is_(None)))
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
