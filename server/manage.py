"""What the `robocopilot db|token|server` subcommands do, callable without a shell."""

from __future__ import annotations

import ipaddress
import json
import os
from pathlib import Path

from server import auth, migrate
from server.db import make_engine, session_factory, writing
from server.models import Role
from server.settings import Settings


def db_upgrade(settings: Settings, revision: str = "head") -> None:
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate.upgrade(settings.sqlalchemy_url, revision)


def create_token(settings: Settings, role: Role, name: str, operator: str | None = None
                 ) -> str:
    """Creates a token directly in the database (the first admin's way in)."""
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with writing(session_factory(engine)) as session:
            _, secret = auth.create_token(session, role, name, operator)
            session.commit()
        return secret
    finally:
        engine.dispose()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve to anything


def exposure_problem(settings: Settings, insecure: bool) -> str | None:
    """Why serving as configured would put the API (which moves a robot) on a network in
    clear text, or None: off loopback it needs TLS, or ``insecure`` said out loud (a
    TLS-terminating reverse proxy in front, a private container network)."""
    if is_loopback(settings.host) or settings.tls or insecure:
        return None
    return (f"serving on {settings.host} puts tokens and robot commands on the network in "
            "clear text: give --tls-cert and --tls-key, or put a TLS-terminating reverse "
            "proxy in front and pass --insecure")


def environment(settings: Settings) -> dict[str, str]:
    """``settings`` as the environment another process reads them from (Settings' own
    ``ROBOCOPILOT_`` variables): strings and paths as they are, the rest as JSON, which is
    how pydantic-settings reads booleans, numbers and lists."""
    out = {}
    for name in sorted(settings.model_fields_set):
        value = getattr(settings, name)
        if value is not None:
            out[f"ROBOCOPILOT_{name.upper()}"] = (str(value) if isinstance(value, str | Path)
                                                  else json.dumps(value))
    return out


def serve(settings: Settings, access_log: bool = True, processes: int = 1) -> None:
    """Serves the API; with ``processes`` > 1, as that many uvicorn worker processes on one
    listening socket, which the kernel hands each new connection to one of (PostgreSQL,
    with the processes' events relayed: ``relay_events``)."""
    import uvicorn

    from server.app import create_app

    if processes > 1 and not settings.relay_events:
        raise ValueError("several server processes need relay_events (and PostgreSQL): "
                         "each process's consoles must hear the others' events")
    db_upgrade(settings)  # once, before any process serves
    common = dict(host=settings.host, port=settings.port,
                  log_level="debug" if settings.dev_mode else "info", access_log=access_log,
                  limit_concurrency=settings.max_concurrency,
                  ssl_certfile=settings.tls_certfile, ssl_keyfile=settings.tls_keyfile,
                  proxy_headers=bool(settings.forwarded_allow_ips),
                  forwarded_allow_ips=settings.forwarded_allow_ips or None)
    if processes == 1:
        uvicorn.run(create_app(settings), **common)  # type: ignore[arg-type]
        return
    # Each worker process builds its own app (server.app.create_app reads Settings from the
    # environment): these settings go there first, for them to inherit.
    os.environ.update(environment(settings))
    uvicorn.run("server.app:create_app", factory=True, workers=processes,
                **common)  # type: ignore[arg-type]
