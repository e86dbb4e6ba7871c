"""PostgreSQL restarted under load: clients upload episodes and heartbeat the robot while
the database goes away and comes back. The server answers 503 (never a 500) while it is
gone, recovers on its own, and every episode ends up stored exactly once."""

from __future__ import annotations

import hashlib
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest
from services import ServerThread, cluster, new_pg_database
from srvtest import episode_archive

from contract.client import ApiClient
from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system

UPLOADERS, EPISODES_EACH = 4, 6


def test_postgres_restart_under_load_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    with cluster() as pg:
        settings = Settings(data_dir=tmp_path / "data", database_url=new_pg_database(pg.url))
        manage.db_upgrade(settings)
        tokens = {role: manage.create_token(settings, role, f"t-{role.value}", operator="p")
                  for role in (Role.OPERATOR, Role.CONTROL)}
        answers: Counter[int] = Counter()

        def counted(response: httpx.Response) -> None:
            answers[response.status_code] += 1

        with ServerThread(settings) as server:
            operator = ApiClient(server.url, tokens[Role.OPERATOR])
            session_id = operator.post("/sessions", {"name": "restart", "task": "pick"})["id"]
            robot = ApiClient(server.url, tokens[Role.CONTROL]).post(
                "/robots", {"name": "sim-1", "backend": "sim"})["id"]
            archives = [[episode_archive(tmp_path / f"e{u}", session_id, steps=20 + i)
                         for i in range(EPISODES_EACH)] for u in range(UPLOADERS)]
            started, stop = threading.Event(), threading.Event()
            failures: list[BaseException] = []

            def upload(mine: list[bytes]) -> None:
                client = ApiClient(server.url, tokens[Role.CONTROL], retries=15)
                client.http.event_hooks["response"] = [counted]
                try:
                    for archive in mine:
                        sha = hashlib.sha256(archive).hexdigest()
                        # As the control process's link does: retry until the server takes it.
                        client.request("POST", "/episodes", content=archive,
                                       params={"sha256": sha})
                        started.set()
                        time.sleep(0.3)
                except BaseException as e:
                    failures.append(e)

            def heartbeat() -> None:
                client = ApiClient(server.url, tokens[Role.CONTROL], retries=15)
                client.http.event_hooks["response"] = [counted]
                while not stop.is_set():
                    try:
                        client.post(f"/robots/{robot}/heartbeat",
                                    {"mode": "policy", "in_control": "policy",
                                     "loop_hz": 500.0, "alerts": []})
                    except BaseException as e:
                        failures.append(e)
                        return
                    time.sleep(0.1)

            threads = [threading.Thread(target=upload, args=(a,)) for a in archives]
            threads += [threading.Thread(target=heartbeat) for _ in range(2)]
            for t in threads:
                t.start()
            assert started.wait(60), "no upload got through before the restart"
            pg.stop("fast")  # every connection of the server's pool is cut
            time.sleep(3.0)
            pg.start()
            for t in threads[:UPLOADERS]:
                t.join(timeout=180)
            stop.set()
            for t in threads[UPLOADERS:]:
                t.join(timeout=60)

            assert failures == []
            assert 503 in answers, f"the outage was never seen: {answers}"
            assert not {code for code in answers if code >= 500} - {503}, answers
            stored = operator.get("/episodes", session_id=session_id)
            assert len(stored) == UPLOADERS * EPISODES_EACH  # each once: none lost, none twice
            assert len({e["id"] for e in stored}) == len(stored)
            sent = {hashlib.sha256(a).hexdigest() for mine in archives for a in mine}
            assert {e["artifact_sha256"] for e in stored} == sent
