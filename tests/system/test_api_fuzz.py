"""Property-based fuzzing of the whole REST API from its own OpenAPI schema (schemathesis):
valid and invalid bodies, parameters and headers on every operation, against a real
uvicorn server on SQLite and on PostgreSQL. Whatever the input, no answer is a 5xx."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from services import ServerThread, new_pg_database

from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system

# Per operation and database; raise it for a longer hunt (ROBOCOPILOT_FUZZ_EXAMPLES=1000).
EXAMPLES_PER_OPERATION = int(os.environ.get("ROBOCOPILOT_FUZZ_EXAMPLES", "40"))
STREAMS = "/api/v1/events"  # never ends by design; its inputs are covered in the role matrix


@schemathesis.serializer("application/x-tar")
def _raw_bytes(ctx: Any, value: Any) -> bytes:
    """Episode archives go up as raw bytes: whatever was generated, sent as it is."""
    return value if isinstance(value, bytes) else str(value).encode()


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def fuzzed(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[dict[str, Any]]:
    data = tmp_path_factory.mktemp("fuzz")
    url = (f"sqlite:///{data / 'robocopilot.db'}" if request.param == "sqlite"
           else new_pg_database(request.getfixturevalue("pg_server")))
    s = Settings(data_dir=data, database_url=url, max_upload_bytes=1_000_000,
                 login_max_failures=1_000_000)
    manage.db_upgrade(s)
    admin = manage.create_token(s, Role.ADMIN, "fuzz", operator="fuzzer")
    with ServerThread(s) as server:
        yield {"url": server.url, "headers": {"Authorization": f"Bearer {admin}"}}


def _operations() -> dict[str, Any]:
    """Every operation of the app's OpenAPI schema, by label; the schema is static, so it is
    read at collection time from an app that is never started."""
    from server.app import create_app

    spec = create_app(Settings(data_dir="unused")).openapi()
    found = (r.ok() for r in schemathesis.openapi.from_dict(spec).get_all_operations())
    return {op.label: op for op in found if op.path != STREAMS}


OPERATIONS = _operations()
MODES = [schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE]


@pytest.mark.parametrize("label", sorted(OPERATIONS))
def test_no_input_gets_a_server_error(label: str, fuzzed: dict[str, Any]) -> None:
    """Valid and schema-violating requests alike: the answer is never a 5xx."""
    operation = OPERATIONS[label]
    strategy = st.one_of(*(operation.as_strategy(mode) for mode in MODES))
    sent = []

    @given(strategy)
    @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def check(case: Any) -> None:
        # The admin token reaches every route, so inputs get past authentication.
        response = case.call_and_validate(base_url=fuzzed["url"], headers=fuzzed["headers"],
                                          checks=[schemathesis.checks.not_a_server_error])
        sent.append(response.status_code)

    check()
    assert sent, "no request was generated"
    print(f"fuzzed {label}: {len(sent)} requests, answers {sorted(set(sent))}")
