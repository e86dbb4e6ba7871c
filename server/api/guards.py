"""Request guards that apply to every route before it runs."""

from __future__ import annotations

import inspect
import re
from collections.abc import Awaitable, Callable
from typing import Any

import anyio
from fastapi import HTTPException, status
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api.problems import problem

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
            await problem(422, f"the URL: {NUL_REFUSED}")(scope, receive, send)
            return
        await self.app(scope, receive, send)


# Methods whose requests carry a body the API reads.
BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


DRAIN_MAX = 8 << 20  # bytes: a refused body up to this size is read and dropped
DRAIN_SECONDS = 10.0


async def _discard(receive: Receive, most: int) -> None:
    """Reads and drops up to ``most`` bytes of the request body, for at most a while."""
    seen = 0
    with anyio.move_on_after(DRAIN_SECONDS):
        while seen <= most:
            message = await receive()
            if message["type"] != "http.request":
                return
            seen += len(message.get("body", b""))
            if not message.get("more_body", False):
                return


class BoundedBodies:
    """Every API request that carries a body is authenticated, and its size bounded,
    before a byte of the body is read.

    FastAPI reads and parses a JSON body before it runs a route's dependencies, so without
    this an unauthenticated client could make the server buffer and parse any amount (a
    50 MiB body to POST /jobs took 34 s and 1.2 GB to answer 401). Here the token is checked
    first (a token found valid a moment ago from memory, any other in a worker thread: it is
    a database lookup), the declared Content-Length is held
    against the route's cap, and the bytes as they stream in are counted against it too (a
    chunked body declares none). Uploads (`uploads`: method and path pattern) get the
    upload cap and stream to disk in their routes; every other body is JSON, under a small
    cap, so parsing it on the event loop stays cheap. The principal found here is handed to
    the route (`scope["state"]["principal"]`), which does not look the token up again.
    """

    def __init__(self, app: ASGIApp, *, prefix: str, json_limit: int, upload_limit: int,
                 uploads: tuple[tuple[str, re.Pattern[str]], ...],
                 authenticate: Callable[[Request], Awaitable[object]]) -> None:
        self.app, self.prefix = app, prefix
        self.json_limit, self.upload_limit, self.uploads = json_limit, upload_limit, uploads
        self.authenticate = authenticate

    def is_upload(self, scope: Scope) -> bool:
        return any(m == scope["method"] and p.fullmatch(scope["path"]) for m, p in self.uploads)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (scope["type"] != "http" or scope["method"] not in BODY_METHODS
                or not scope["path"].startswith(self.prefix)):
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        limit = self.upload_limit if self.is_upload(scope) else self.json_limit
        drain = 0
        try:
            principal = await self.authenticate(request)
            declared = request.headers.get("content-length")
            if declared is not None and declared.isdigit() and int(declared) > limit:
                # A known client's body a little over the cap is read and dropped before
                # the answer: closed with it unread, the connection is reset, and a
                # streaming proxy in front (docs/nginx.conf) answers 502 for our 413.
                drain = int(declared) if int(declared) <= DRAIN_MAX else 0
                raise too_large(f"a body of {declared} bytes", limit)
        except Exception as exc:
            # Answered as the app answers it (401, 429, 413, and 503 for a database away),
            # without reading the body (but the small excess above): the server closes the
            # connection after.
            handler = _handler_for(scope, exc)
            if handler is None:
                raise
            response = handler(request, exc)
            if inspect.isawaitable(response):
                response = await response
            if drain:
                await _discard(receive, drain)
            await response(scope, receive, send)
            return
        scope.setdefault("state", {})["principal"] = principal
        seen = 0

        async def bounded() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # Raised where the route reads: FastAPI passes an HTTPException on as
                    # it is, and the upload routes discard what they staged.
                    raise too_large(f"a body of more than {seen} bytes", limit)
            return message

        await self.app(scope, bounded, send)


def _handler_for(scope: Scope, exc: Exception) -> Callable[..., Any] | None:
    """The app's own exception handler for ``exc`` (nearest class first), if it has one."""
    handlers = getattr(scope.get("app"), "exception_handlers", {})
    return next((handlers[cls] for cls in type(exc).__mro__ if cls in handlers), None)


def too_large(what: str, limit: int) -> HTTPException:
    return HTTPException(status.HTTP_413_CONTENT_TOO_LARGE,
                         f"{what} exceeds this route's limit of {limit} bytes")
