"""Typed dependencies: settings, sessions, the caller's token and role checks.

Those that only read memory are ``async``: FastAPI runs a sync dependency on the thread
pool, and on a busy server each such turn costs more than the work itself."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Query, Request, Security, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from server import auth
from server.artifacts import ArtifactStore
from server.db import writing
from server.events import LOGIN_FAILURE, Broker
from server.frames import FrameStore
from server.jobs import JobStore
from server.live import CommandHints, LiveRobots
from server.models import Role
from server.ratelimit import LoginLimiter, retry_after_header
from server.settings import Settings


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_factory(request: Request) -> sessionmaker[Session]:
    factory: sessionmaker[Session] = request.app.state.sessions
    return factory


def get_session(factory: Annotated[sessionmaker[Session], Depends(get_factory)]
                ) -> Iterator[Session]:
    with factory() as session:
        yield session


def get_writing_session(factory: Annotated[sessionmaker[Session], Depends(get_factory)]
                        ) -> Iterator[Session]:
    with writing(factory) as session:
        yield session


async def get_store(request: Request) -> ArtifactStore:
    store: ArtifactStore = request.app.state.store
    return store


async def get_broker(request: Request) -> Broker:
    broker: Broker = request.app.state.broker
    return broker


async def get_frames(request: Request) -> FrameStore:
    frames: FrameStore = request.app.state.frames
    return frames


async def get_live(request: Request) -> LiveRobots:
    live: LiveRobots = request.app.state.live
    return live


async def get_hints(request: Request) -> CommandHints:
    hints: CommandHints = request.app.state.hints
    return hints


async def get_jobs(request: Request) -> JobStore:
    jobs: JobStore = request.app.state.jobs
    return jobs


SettingsDep = Annotated[Settings, Depends(get_settings)]
FactoryDep = Annotated[sessionmaker[Session], Depends(get_factory)]
SessionDep = Annotated[Session, Depends(get_session)]
# For mutating routes: one transaction holding the write lock (SQLite) from its start.
WriteSessionDep = Annotated[Session, Depends(get_writing_session)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]
BrokerDep = Annotated[Broker, Depends(get_broker)]
JobsDep = Annotated[JobStore, Depends(get_jobs)]
FramesDep = Annotated[FrameStore, Depends(get_frames)]
LiveDep = Annotated[LiveRobots, Depends(get_live)]
HintsDep = Annotated[CommandHints, Depends(get_hints)]

bearer = HTTPBearer(auto_error=False, description="an API token: robocopilot token create")


@dataclass(frozen=True)
class Principal:
    token_id: str
    role: Role
    name: str  # the operator's name when the token belongs to one, else the token's


async def get_token_cache(request: Request) -> auth.TokenCache[Principal]:
    cache: auth.TokenCache[Principal] = request.app.state.tokens
    return cache


TokenCacheDep = Annotated[auth.TokenCache[Principal], Depends(get_token_cache)]


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail,
                         headers={"WWW-Authenticate": "Bearer"})


def _secret(credentials: HTTPAuthorizationCredentials | None, token: str | None = None
            ) -> str | None:
    return credentials.credentials if credentials else token


def _remembered(request: Request, secret: str | None) -> Principal | None:
    """The principal of a token found valid within the cache's time, without a query."""
    return request.app.state.tokens.get(auth.hash_token(secret)) if secret else None


def _principal(request: Request, factory: sessionmaker[Session], secret: str | None
               ) -> Principal:
    if not secret:
        raise _unauthorized("missing bearer token")
    cache: auth.TokenCache[Principal] = request.app.state.tokens
    digest = auth.hash_token(secret)
    found = cache.get(digest)
    if found is not None:
        return found
    # A short session of its own, closed before the route's transaction begins.
    with factory() as session:
        token = auth.find_token(session, secret)
        if token is not None:  # a valid token is never locked out (server/ratelimit.py)
            name = token.operator.name if token.operator is not None else token.name
            principal = Principal(token.id, Role(token.role), name)
            cache.put(digest, token.id, principal)
            return principal
    limiter: LoginLimiter = request.app.state.login_limiter
    address = request.client.host if request.client else "unknown"
    now = time.monotonic()
    wait = limiter.retry_after(address, now)
    if wait > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"too many unknown tokens from {address}; try again in "
                            f"{wait:.0f} s", headers={"Retry-After": retry_after_header(wait)})
    # Counted by every server process's limiter (server.app, server.relay), this one's too.
    broker: Broker = request.app.state.broker
    broker.publish(LOGIN_FAILURE, {"address": address})
    raise _unauthorized("unknown or revoked token")


async def _resolve(request: Request, secret: str | None) -> Principal:
    """From the cache on the event loop; else looked up in the database on the pool."""
    found = _remembered(request, secret)
    if found is not None:
        return found
    return await run_in_threadpool(_principal, request, request.app.state.sessions, secret)


async def get_principal(request: Request,
                        credentials: Annotated[HTTPAuthorizationCredentials | None,
                                               Depends(bearer)],
                        ) -> Principal:
    # Found already, before the body was read (server.api.guards.BoundedBodies).
    found = request.scope.get("state", {}).get("principal")
    if isinstance(found, Principal):
        return found
    return await _resolve(request, _secret(credentials))


async def authenticate(request: Request) -> Principal:
    """The request's principal from its bearer token, as `get_principal` finds it (401,
    429); for the guard that checks it before a body is read."""
    scheme, _, secret = request.headers.get("authorization", "").partition(" ")
    return await _resolve(request, secret.strip() if scheme.lower() == "bearer" else None)


async def get_stream_principal(
        request: Request,
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
        token: Annotated[str | None, Query(description="for EventSource, which cannot "
                                                       "send headers")] = None,
) -> Principal:
    return await _resolve(request, _secret(credentials, token))


def require(*roles: Role) -> Callable[[Principal], Awaitable[Principal]]:
    """A dependency admitting the given roles (and admin, which may do everything)."""
    allowed = frozenset(roles) | {Role.ADMIN}
    # As Security scopes, the roles appear in the operation's security requirement of the
    # OpenAPI document (3.1: role names for a non-OAuth scheme), which declares its 403.
    scopes = sorted(r.value for r in allowed)

    async def check(principal: Principal = Security(get_principal, scopes=scopes)
                    ) -> Principal:
        if principal.role not in allowed:
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"role {principal.role.value} may not do this; needs one of "
                                f"{sorted(r.value for r in allowed)}")
        return principal

    return check


Reader = Annotated[Principal, Depends(get_principal)]  # any valid token may read
Admin = Annotated[Principal, Depends(require(Role.ADMIN))]
OperatorRole = Annotated[Principal, Depends(require(Role.OPERATOR))]
ControlRole = Annotated[Principal, Depends(require(Role.CONTROL))]
WorkerRole = Annotated[Principal, Depends(require(Role.WORKER))]
Uploader = Annotated[Principal, Depends(require(Role.CONTROL, Role.OPERATOR))]
ArtifactWriter = Annotated[Principal, Depends(require(Role.WORKER, Role.CONTROL))]
StreamReader = Annotated[Principal, Depends(get_stream_principal)]


async def json_body(request: Request) -> None:
    """415 for a body that is not JSON on a route that reads JSON. A dependency of every
    API route, so that it runs once the route is found (a method the path does not take
    is a 405, whatever its body) and before the body is validated against the model."""
    route = request.scope.get("route")
    if getattr(route, "body_field", None) is None:
        return  # takes no JSON body (the uploads check their own types)
    headers = request.headers
    if headers.get("content-length") in (None, "0") and "transfer-encoding" not in headers:
        return  # no body: the model says whether one was needed
    media = headers.get("content-type", "").split(";")[0].strip()
    if not is_json(media):
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            "this route takes a JSON body (application/json), not "
                            f"{media or 'one without a Content-Type'}")


def is_json(media_type: str) -> bool:
    """application/json, or a structured +json type (RFC 6839)."""
    media_type = media_type.lower()
    return media_type == "application/json" or (media_type.startswith("application/")
                                                and media_type.endswith("+json"))


def not_found(what: str, ident: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {ident} not found")


# For the routes whose body names other resources: their 409 (see ``unknown_reference``).
NAMES_RESOURCES: dict[int | str, dict[str, Any]] = {
    409: {"description": "a resource the body names does not exist"}}


def unknown_reference(what: str, ident: str) -> HTTPException:
    return conflict(f"{what} {ident} does not exist")


def conflict(detail: str) -> HTTPException:
    """409, for a body that names what the server does not hold. Not 404, which says the
    path's own resource is missing (a round opened in a session that exists, naming a
    policy that does not, is not a missing session); not 422, which says the request is
    malformed, when it is the server's state that lacks."""
    return HTTPException(status.HTTP_409_CONFLICT, detail)


def unprocessable(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail)
