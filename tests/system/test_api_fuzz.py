"""The whole REST API fuzzed from its own OpenAPI document by schemathesis, with every
check it has, against a real uvicorn server on SQLite and on PostgreSQL.

All four phases run: the schema's examples, coverage (boundary and negated values for
each keyword), property-based fuzzing of valid and invalid requests, and the stateful
phase, which chains operations through the links it infers (create a session, open a
round in it, close it; enqueue a job, cancel it; ...). Every check is on: no 5xx, every
status and body as documented (the one problem shape included), valid requests accepted
and invalid ones refused, no unsupported method answered but with 405, auth not ignored,
a deleted resource gone. The run fails on any failure of any check, and on fewer cases
than it is meant to send.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from services import ServerThread, new_pg_database

from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system

HERE = Path(__file__).resolve().parent
# Per operation and phase; raise it for a longer hunt (ROBOCOPILOT_FUZZ_EXAMPLES=200).
EXAMPLES_PER_OPERATION = int(os.environ.get("ROBOCOPILOT_FUZZ_EXAMPLES", "50"))
MIN_CASES = 3000  # per database, over the four phases
STREAMS = "/api/v1/events"  # never ends by design; its inputs are covered in the role matrix
SEED = 20261221  # the same cases every run; a failure is reproduced by running it again


@pytest.fixture(params=["sqlite", "postgresql"])
def fuzzed(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[dict[str, Any]]:
    url = (f"sqlite:///{tmp_path / 'robocopilot.db'}" if request.param == "sqlite"
           else new_pg_database(request.getfixturevalue("pg_server")))
    s = Settings(data_dir=tmp_path / "data", database_url=url, max_upload_bytes=1_000_000,
                 login_max_failures=1_000_000)
    manage.db_upgrade(s)
    admin = manage.create_token(s, Role.ADMIN, "fuzz", operator="fuzzer")
    with ServerThread(s) as server:
        me = httpx.get(f"{server.url}/api/v1/whoami",
                       headers={"Authorization": f"Bearer {admin}"}).json()
        yield {"url": server.url, "token": admin, "token_id": me["token_id"]}


def test_every_check_of_every_phase_passes(fuzzed: dict[str, Any], tmp_path: Path) -> None:
    command = [str(Path(sys.executable).with_name("schemathesis")),
               "--config-file", str(HERE / "schemathesis.toml"), "run",
               f"{fuzzed['url']}/openapi.json",
               "--header", f"Authorization: Bearer {fuzzed['token']}",
               "--checks", "all", "--phases", "examples,coverage,fuzzing,stateful",
               "--max-examples", str(EXAMPLES_PER_OPERATION), "--seed", str(SEED),
               "--exclude-path", STREAMS, "--workers", "1", "--no-color",
               "--generation-database", "none", "--request-timeout", "300",
               # NUL is refused everywhere by design (PostgreSQL text cannot hold it; see
               # server.api.guards), which the schema cannot say of free-form JSON such as
               # a command's payload; tests/server sends it to body, path and query.
               "--generation-allow-x00", "false",
               "--suppress-health-check", "all"]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "fuzz_hooks",
           "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
           "ROBOCOPILOT_FUZZ_TOKEN_ID": fuzzed["token_id"]}
    run = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=1800)
    out = run.stdout + run.stderr
    (tmp_path / "schemathesis.log").write_text(out)
    assert run.returncode == 0, out[-20_000:]
    generated = re.search(r"(\d+) generated", out)
    assert generated is not None, out[-5000:]
    cases = int(generated.group(1))
    print(f"schemathesis: {cases} cases, every check passed")
    assert cases >= MIN_CASES, out[-5000:]
    # Not one operation authenticated only to be refused: the fuzzer's token stayed valid.
    assert "Authentication failed" not in out, out[-5000:]
