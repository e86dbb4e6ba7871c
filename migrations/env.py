"""Alembic environment: the URL comes from the caller's config or from server settings."""

from __future__ import annotations

from logging.config import fileConfig
from typing import Any

from alembic import context

from server.db import make_engine
from server.models import Base, UTCDateTime
from server.settings import Settings

config = context.config
if config.config_file_name is not None and config.attributes.get("configure_logging", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

url = config.get_main_option("sqlalchemy.url") or Settings().sqlalchemy_url


def render_item(kind: str, obj: Any, autogen_context: Any) -> str | bool:
    # Revisions must not import server.models, which moves on; UTCDateTime is only a
    # Python-side conversion over a timezone-aware DATETIME.
    if kind == "type" and isinstance(obj, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def run_offline() -> None:
    context.configure(url=url, target_metadata=Base.metadata, literal_binds=True,
                      render_as_batch=True, render_item=render_item)
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            # render_as_batch: SQLite cannot ALTER most things; batch mode copies the table.
            context.configure(connection=connection, target_metadata=Base.metadata,
                              render_as_batch=True, compare_type=True,
                              render_item=render_item)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
