"""Request guards that apply to every route before it runs."""

from __future__ import annotations

from typing import Any

from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

NUL_REFUSED = "text may not contain NUL characters"


def has_nul(value: Any) -> bool:
    """Whether a decoded JSON value holds a NUL character in any string, key or value."""
    if isinstance(value, str):
        return "\x00" in value
    if isinstance(value, dict):
        return any(has_nul(k) or has_nul(v) for k, v in value.items())
    if isinstance(value, list | tuple):
        return any(has_nul(v) for v in value)
    return False


class RefuseNulInUrls:
    """Answers 422 to a path or query string carrying a NUL (%00).

    PostgreSQL text cannot hold NUL (the driver raises before the query is sent) and SQLite
    would keep it silently, so the same request would fail on one database and store junk
    on the other; refusing it up front gives both the same clear answer. JSON bodies get
    the same check in the request models (server.api.schemas.Body).
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and ("\x00" in scope["path"]
                                        or b"%00" in scope["query_string"].lower()):
            await JSONResponse({"detail": f"the URL: {NUL_REFUSED}"}, 422)(scope, receive, send)
            return
        await self.app(scope, receive, send)
