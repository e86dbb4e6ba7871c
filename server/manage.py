"""What the `robocopilot db|token|server` subcommands do, callable without a shell."""

from __future__ import annotations

import ipaddress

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


def serve(settings: Settings, access_log: bool = True) -> None:
    import uvicorn

    from server.app import create_app

    db_upgrade(settings)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level="debug" if settings.dev_mode else "info", access_log=access_log,
                limit_concurrency=settings.max_concurrency,
                ssl_certfile=settings.tls_certfile, ssl_keyfile=settings.tls_keyfile,
                proxy_headers=bool(settings.forwarded_allow_ips),
                forwarded_allow_ips=settings.forwarded_allow_ips or None)
