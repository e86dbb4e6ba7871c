"""Server test fixtures: real SQLite files and a real PostgreSQL cluster, started once per
test session (per xdist worker) in a temp dir on a free loopback port, one fresh database
per test module."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from services import new_pg_database

from server import manage
from server.models import Role
from server.settings import Settings


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest,
                 tmp_path_factory: pytest.TempPathFactory) -> str:
    """An empty database of each kind, fresh per test module."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'robocopilot.db'}"
    return new_pg_database(request.getfixturevalue("pg_server"))


@pytest.fixture(scope="module")
def settings(database_url: str, tmp_path_factory: pytest.TempPathFactory) -> Settings:
    s = Settings(data_dir=tmp_path_factory.mktemp("data"), database_url=database_url,
                 max_upload_bytes=2_000_000, lease_seconds=30,
                 # The role matrix presents an unknown token on every route; the limit
                 # itself is tested on an app of its own.
                 login_max_failures=100_000)
    manage.db_upgrade(s)
    return s


@pytest.fixture(scope="module")
def tokens(settings: Settings) -> dict[Role, str]:
    return {role: manage.create_token(settings, role, f"test-{role.value}",
                                      operator=f"{role.value}-person")
            for role in Role}


@pytest.fixture(scope="module")
def client(settings: Settings) -> Iterator[TestClient]:
    from server.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c
