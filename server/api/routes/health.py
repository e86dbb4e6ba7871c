from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from server.api.deps import SessionDep
from server.api.schemas import Health

router = APIRouter(tags=["health"])
VERSION = "0.1.0"


@router.get("/health", summary="liveness and database reachability; needs no token")
def health(session: SessionDep) -> Health:
    try:
        session.execute(text("SELECT 1"))
        database = "ok"
    except SQLAlchemyError as e:
        database = f"unreachable: {type(e).__name__}"
    return Health(status="ok", database=database, version=VERSION)
