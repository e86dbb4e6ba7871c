"""What the `robocopilot db|token|server` subcommands do, callable without a shell."""

from __future__ import annotations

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


def serve(settings: Settings, access_log: bool = True) -> None:
    import uvicorn

    from server.app import create_app

    db_upgrade(settings)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level="debug" if settings.dev_mode else "info", access_log=access_log,
                limit_concurrency=settings.max_concurrency)
