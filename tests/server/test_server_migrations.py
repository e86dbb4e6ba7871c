"""Alembic: empty -> head -> base -> head on SQLite and PostgreSQL, and the schema matches
the models (nothing left for autogenerate)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, inspect

from server import migrate
from server.models import Base

REPO = Path(__file__).resolve().parents[2]


def tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_downgrade_roundtrip(database_url: str) -> None:
    migrate.upgrade(database_url)
    assert tables(database_url) == set(Base.metadata.tables)
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    finally:
        engine.dispose()
    assert diff == []
    migrate.downgrade(database_url, "base")
    assert tables(database_url) == set()
    migrate.upgrade(database_url)
    assert tables(database_url) == set(Base.metadata.tables)


def test_cli_db_upgrade_from_any_directory(tmp_path: Path) -> None:
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "data")}
    env.pop("ROBOCOPILOT_DATABASE_URL", None)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    subprocess.run([sys.executable, "-m", "robocopilot.cli", "db", "upgrade"], cwd=cwd,
                   env=env, check=True, capture_output=True)
    assert tables(f"sqlite:///{tmp_path / 'data' / 'robocopilot.db'}") == set(
        Base.metadata.tables)
    out = subprocess.run([sys.executable, "-m", "robocopilot.cli", "token", "create",
                          "--role", "worker", "--name", "gpu"], cwd=cwd, env=env,
                         check=True, capture_output=True, text=True).stdout
    assert out.startswith("rcp_") and len(out.strip()) > 40


def test_token_create_on_a_data_dir_not_made_yet_makes_it(tmp_path: Path) -> None:
    """It ended in a SQLAlchemy traceback (`unable to open database file`)."""
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(tmp_path / "new" / "data")}
    env.pop("ROBOCOPILOT_DATABASE_URL", None)
    out = subprocess.run([sys.executable, "-m", "robocopilot.cli", "token", "create",
                          "--role", "operator", "--name", "first"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("rcp_")
    assert tables(f"sqlite:///{tmp_path / 'new' / 'data' / 'robocopilot.db'}") == set(
        Base.metadata.tables)


def test_token_create_against_a_database_it_cannot_reach_says_so_plainly() -> None:
    env = {**os.environ,
           "ROBOCOPILOT_DATABASE_URL": "postgresql://lab:hunter2@127.0.0.1:1/robocopilot"}
    out = subprocess.run([sys.executable, "-m", "robocopilot.cli", "token", "create",
                          "--role", "operator", "--name", "first"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "cannot create a token in the database at" in out.stderr
    assert "127.0.0.1:1" in out.stderr and "Traceback" not in out.stderr
    assert "hunter2" not in out.stderr  # the password is not printed


def test_stored_demonstrations_stop_counting_as_interventions(database_url: str) -> None:
    """Migration 0004: the human run that started an episode was stored as a take-over."""
    from datetime import UTC, datetime

    from sqlalchemy.orm import Session

    from server.models import Artifact, Episode, TeachingSession

    migrate.downgrade(database_url, "base")
    migrate.upgrade(database_url, "0003")
    engine = create_engine(database_url)
    stored = {"demo": [[0, 40]], "dagger": [[0, 3], [10, 12]], "clean": [[5, 9]], "none": []}
    try:
        with Session(engine) as s:
            s.add(TeachingSession(id="s1", name="n", task="pick", created_by="t"))
            s.add(Artifact(sha256="a" * 64, size=1))
            s.flush()
            for name, segments in stored.items():
                s.add(Episode(id=name, session_id="s1", artifact_sha256="a" * 64,
                              content_hash="c" * 64, size_bytes=1, task="pick", operator="o",
                              num_steps=40, num_human_steps=1, interventions=segments,
                              recorded_at=datetime.now(UTC)))
            s.commit()
        migrate.upgrade(database_url)
        with Session(engine) as s:
            after = {e.id: e.interventions for e in s.query(Episode)}
            assert after == {"demo": [], "dagger": [[10, 12]], "clean": [[5, 9]], "none": []}
            s.query(Episode).delete()
            s.query(Artifact).delete()
            s.query(TeachingSession).delete()
            s.commit()
    finally:
        engine.dispose()


@pytest.mark.parametrize(("kind", "before"), [("replay_episode", "0009"),
                                              ("mark_correction", "0010")])
def test_a_new_command_is_a_kind_the_database_takes_and_others_still_are_not(
        database_url: str, kind: str, before: str) -> None:
    """Migrations 0010 (replaying an episode) and 0011 (marking a recovery's end) widen the
    command kinds' check; the index and the status check stay, and going back drops the
    commands the old check could not hold."""
    from sqlalchemy import text
    from sqlalchemy.exc import IntegrityError

    def insert(conn: Any, command_id: str, kind: str, status: str = "pending") -> None:
        conn.execute(text(
            "INSERT INTO robot_commands (id, robot_id, kind, payload, status, issued_by, "
            "created_at) VALUES (:id, 'r1', :kind, '{}', :status, 'op', CURRENT_TIMESTAMP)"),
            {"id": command_id, "kind": kind, "status": status})

    migrate.downgrade(database_url, "base")
    migrate.upgrade(database_url)
    engine = create_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO robots (id, name, backend, registered_at, state) "
                              "VALUES ('r1', 'sim-1', 'sim', CURRENT_TIMESTAMP, '{}')"))
            insert(conn, "c1", kind)
            insert(conn, "c2", "estop")
        for bad_kind, status in (("replay_everything", "pending"), ("estop", "lost")):
            with pytest.raises(IntegrityError), engine.begin() as conn:
                insert(conn, "bad", bad_kind, status)
        assert any(i["name"] == "ix_robot_commands_robot_id"
                   for i in inspect(engine).get_indexes("robot_commands"))
        engine.dispose()
        migrate.downgrade(database_url, before)
        with engine.begin() as conn:
            kinds = conn.execute(text("SELECT kind FROM robot_commands")).scalars().all()
            assert kinds == ["estop"]
        with pytest.raises(IntegrityError), engine.begin() as conn:
            insert(conn, "c3", kind)
        migrate.upgrade(database_url)
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM robot_commands"))
            conn.execute(text("DELETE FROM robots"))
    finally:
        engine.dispose()
