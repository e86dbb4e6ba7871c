"""The FastAPI application factory."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import timedelta
from typing import Any

import anyio.to_thread
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi import APIRouter, Depends, FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match, Mount
from starlette.types import Scope

from server import auth
from server.api import deps
from server.api.guards import BoundedBodies, RefuseNulInUrls
from server.api.problems import allowed_methods, document, problem, validation_problem
from server.api.routes import (
    artifacts,
    console,
    episodes,
    events,
    frames,
    health,
    jobs,
    policies,
    robots,
    sessions,
    tokens,
)
from server.artifacts import ArtifactStore, StoreFull
from server.db import make_engine, session_factory, writing
from server.events import LOGIN_FAILURE, Broker
from server.frames import FrameStore
from server.jobs import JobNotFound, JobStore
from server.live import CommandHints, LiveRobots
from server.migrate import alembic_config
from server.models import Role
from server.queue import QueueError, QueuePolicy
from server.ratelimit import LoginLimiter
from server.relay import PgRelay
from server.settings import Settings
from server.shipped import shipped

log = logging.getLogger("robocopilot.server")
API_PREFIX = "/api/v1"
# The routes that take a raw upload (streamed to disk, under max_upload_bytes); every other
# request body is JSON, under max_json_bytes.
UPLOADS = (("POST", re.compile(API_PREFIX + "/episodes")),
           ("PUT", re.compile(API_PREFIX + "/artifacts/[0-9a-f]{64}")),
           # Bounded by max_frame_bytes in its route.
           ("PUT", re.compile(API_PREFIX + "/robots/[^/]+/frames/[^/]+")))
BOOTSTRAP_TOKEN_FILE = "admin-token"
WEB_DIR = shipped("web")


class ConsoleFiles(StaticFiles):
    """The browser console. Its files keep their names across versions (no build step, no
    hashed names), so browsers must revalidate each one (ETag, 304) instead of caching."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers["Cache-Control"] = "no-cache"
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response


class ConsoleMount(Mount):
    """The console's files at `/`, except under the API's prefix: a catch-all mount would
    fully match an API path whose route exists for another method, and the router takes a
    full match before a method mismatch, so a GET on a POST-only route answered 404 from
    the file mount instead of 405."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        if scope["type"] == "http" and str(scope.get("path", "")).startswith(API_PREFIX + "/"):
            return Match.NONE, {}
        return super().matches(scope)


class SchemaError(RuntimeError):
    pass


def check_schema(engine: Engine, url: str) -> None:
    """Refuse to serve a database whose schema is not the code's (run db upgrade)."""
    head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
    with engine.connect() as conn:
        current = MigrationContext.configure(conn).get_current_revision()
    if current != head:
        raise SchemaError(f"database is at revision {current}, the code needs {head}: "
                          "run `robocopilot db upgrade`")


def bootstrap_admin(settings: Settings, factory: sessionmaker[Session]) -> None:
    """The first start writes an admin token to <data_dir>/admin-token (mode 0600), so
    someone with the machine's account can take over; later starts create nothing."""
    with writing(factory) as session:
        if auth.has_admin(session):
            return
        _, secret = auth.create_token(session, Role.ADMIN, "bootstrap admin")
        path = settings.data_dir / BOOTSTRAP_TOKEN_FILE
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secret + "\n")
        session.commit()
    log.warning("no admin token existed: created one, saved in %s", path)


async def flush_live(live: LiveRobots, every: float) -> None:
    """Writes the robots' reports behind them (server.live), until cancelled. A flush
    that fails (the database away) is retried with the next: the reports wait in memory."""
    while True:
        await asyncio.sleep(every)
        try:
            await anyio.to_thread.run_sync(live.flush)
        except SQLAlchemyError as e:
            log.warning("robot states not written yet: %s", e)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.worker_threads
        engine = make_engine(settings.sqlalchemy_url, echo=settings.dev_mode)
        store: ArtifactStore | None = None
        relay: PgRelay | None = None
        try:
            check_schema(engine, settings.sqlalchemy_url)
            factory = session_factory(engine)
            bootstrap_admin(settings, factory)
            app.state.settings = settings
            app.state.sessions = factory
            app.state.store = store = ArtifactStore(settings.artifacts_dir)
            store.open()
            app.state.tokens = auth.TokenCache(settings.token_cache_seconds)
            app.state.login_limiter = limiter = LoginLimiter(settings.login_max_failures,
                                                             settings.login_window_seconds)
            app.state.broker = broker = Broker(settings.sse_queue_size,
                                               loop=asyncio.get_running_loop())
            app.state.live = live = LiveRobots(factory)
            app.state.hints = hints = CommandHints(settings.command_recheck_seconds)
            broker.listen("command", lambda command: hints.issued(command["robot_id"]))
            # Failed logins count in every process: a client cannot spread its guesses.
            broker.listen(LOGIN_FAILURE,
                          lambda failure: limiter.failed(failure["address"], time.monotonic()))
            if settings.relay_events:
                relay = PgRelay(settings.sqlalchemy_url, broker.deliver_remote)
                broker.relay = relay.send
                relay.start()
            flusher = asyncio.create_task(flush_live(live, settings.live_flush_seconds))
            app.state.frames = FrameStore()
            app.state.jobs = JobStore(factory, QueuePolicy(
                lease=timedelta(seconds=settings.lease_seconds),
                backoff=timedelta(seconds=settings.backoff_seconds),
                backoff_max=timedelta(seconds=settings.backoff_max_seconds)))
            yield
            flusher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await flusher
            await anyio.to_thread.run_sync(live.flush)  # the last reports
        finally:
            if relay is not None:
                relay.stop()
            if store is not None:
                store.close()
            engine.dispose()

    app = FastAPI(title="RoboCopilot", version=health.VERSION, lifespan=lifespan,
                  description="Operator console service for human-in-the-loop robot "
                              "learning. Every route but /api/v1/health needs a bearer "
                              "token; mutating routes need a role.")
    app.add_middleware(BoundedBodies, prefix=API_PREFIX + "/",
                       json_limit=settings.max_json_bytes,
                       upload_limit=settings.max_upload_bytes, uploads=UPLOADS,
                       authenticate=deps.authenticate)
    app.add_middleware(RefuseNulInUrls)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["*"], allow_headers=["Authorization",
                                                               "Content-Type"])
    api = APIRouter(prefix=API_PREFIX, dependencies=[Depends(deps.json_body)])
    for module in (health, tokens, sessions, episodes, artifacts, policies, jobs, robots,
                   frames, events, console):
        api.include_router(module.router)
    app.include_router(api)
    # Last, so every API route matches before the catch-all file mount.
    app.router.routes.append(ConsoleMount("/", ConsoleFiles(directory=WEB_DIR, html=True),
                                          name="console"))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        headers = dict(exc.headers or {})
        if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
            allowed = allowed_methods(app.openapi(), request.url.path)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
        return problem(exc.status_code, exc.detail, headers)

    @app.exception_handler(QueueError)
    async def _queue_error(_: Request, exc: QueueError) -> Response:
        return problem(status.HTTP_409_CONFLICT, str(exc))

    @app.exception_handler(JobNotFound)
    async def _job_not_found(_: Request, exc: JobNotFound) -> Response:
        return problem(status.HTTP_404_NOT_FOUND, f"job {exc} not found")

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> Response:
        return validation_problem(exc.errors())

    @app.exception_handler(StoreFull)
    async def _store_full(_: Request, exc: StoreFull) -> Response:
        log.error("%s", exc)
        return problem(status.HTTP_507_INSUFFICIENT_STORAGE, str(exc))

    async def _database_unavailable(_: Request, exc: Exception) -> Response:
        # The database restarting or unreachable (or SQLite busy past its timeout): nothing
        # was committed, so the client may simply retry, which contract.client does on 5xx.
        log.error("database unavailable: %s", getattr(exc, "orig", exc))
        return problem(status.HTTP_503_SERVICE_UNAVAILABLE,
                       "the database is unavailable; retry shortly", {"Retry-After": "2"})

    app.add_exception_handler(OperationalError, _database_unavailable)
    app.add_exception_handler(InterfaceError, _database_unavailable)

    @app.exception_handler(IntegrityError)
    async def _integrity(_: Request, exc: IntegrityError) -> Response:
        return problem(status.HTTP_409_CONFLICT, f"conflicts with stored data: {exc.orig}")

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            spec = get_openapi(title=app.title, version=app.version,
                               description=app.description, routes=app.routes)
            app.openapi_schema = document(spec)
            # The presets are the lab's (settings), so the document names this server's.
            plan = app.openapi_schema["components"]["schemas"]["TrainingPlan"]
            plan["properties"]["preset"]["enum"] = sorted(settings.presets)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
