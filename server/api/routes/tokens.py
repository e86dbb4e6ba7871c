from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from sqlalchemy import select

from server import auth
from server.api.deps import (
    Admin,
    Reader,
    SessionDep,
    TokenCacheDep,
    WriteSessionDep,
    not_found,
)
from server.api.schemas import TokenCreate, TokenCreated, TokenOut, WhoAmI
from server.models import ApiToken, Role, utcnow

router = APIRouter(tags=["auth"])


@router.get("/whoami")
def whoami(principal: Reader) -> WhoAmI:
    return WhoAmI(token_id=principal.token_id, role=principal.role, name=principal.name)


@router.post("/tokens", status_code=status.HTTP_201_CREATED)
def create_token(body: TokenCreate, session: WriteSessionDep, _: Admin) -> TokenCreated:
    token, secret = auth.create_token(session, body.role, body.name, body.operator)
    session.commit()
    return TokenCreated(**TokenOut.model_validate(token).model_dump(), token=secret)


@router.get("/tokens")
def list_tokens(session: SessionDep, _: Admin) -> list[TokenOut]:
    rows = session.scalars(select(ApiToken).order_by(ApiToken.created_at)).all()
    return [TokenOut.model_validate(t) for t in rows]


@router.delete("/tokens/{token_id}",
                responses={409: {"description": "the last admin token is not revoked"}})
def revoke_token(token_id: str, session: WriteSessionDep, _: Admin,
                 cache: TokenCacheDep) -> TokenOut:
    token = session.get(ApiToken, token_id)
    if token is None:
        raise not_found("token", token_id)
    if token.revoked_at is None:
        if token.role is Role.ADMIN and auth.active_admins(session) <= 1:
            # Nobody could create or revoke tokens any more, this one included.
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "the last admin token cannot be revoked: create another "
                                "admin token first")
        auth.revoke(token, utcnow())
        session.commit()
    cache.forget(token.id)  # refused from the next request on, in this process
    return TokenOut.model_validate(token)
