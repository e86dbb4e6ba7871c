"""Engine and sessions. On SQLite, writing transactions start with BEGIN IMMEDIATE: one
writer at a time, taken up front, so a read-then-write never fails on a stale snapshot."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

# Execution option that makes the SQLite transaction of a session take the write lock first.
IMMEDIATE = "robocopilot_immediate"


def make_engine(url: str, echo: bool = False) -> Engine:
    if not url.startswith("sqlite"):
        return create_engine(url, echo=echo, pool_pre_ping=True, pool_size=16,
                             max_overflow=64)
    engine = create_engine(url, echo=echo, pool_size=16, max_overflow=64,
                           connect_args={"check_same_thread": False, "timeout": 30})

    @event.listens_for(engine, "connect")
    def _connect(dbapi_conn: Any, _record: Any) -> None:
        # Let SQLAlchemy (the "begin" hook below) issue BEGIN, not the driver.
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        # synchronous=FULL: in WAL mode NORMAL lets a power cut undo the last commits, and
        # a robot told 201 keeps its copy only as "uploaded"; FULL costs an fsync of the
        # log per commit (0.3 ms here).
        for pragma in ("journal_mode=WAL", "foreign_keys=ON", "synchronous=FULL",
                       "busy_timeout=30000"):
            cursor.execute(f"PRAGMA {pragma}")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get(IMMEDIATE, False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def writing(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session whose transaction holds the write lock from its start (SQLite); on
    PostgreSQL rows are locked explicitly (FOR UPDATE) where it matters."""
    # The lock is taken lazily, by the first statement, on the thread that runs it: taken
    # in a FastAPI dependency it would be held while the route waits for a worker thread,
    # and with the thread pool full of requests waiting for the lock, nobody gets it back
    # before the busy timeout ("database is locked" under load).
    engine = factory.kw["bind"]
    with factory(bind=engine.execution_options(**{IMMEDIATE: True})) as session:
        yield session
