"""Many writers at once against a real uvicorn server with a deliberately small thread pool:
none may fail. (A write lock taken in a route's dependency was held while the route waited
for a thread that lock-waiting requests occupied: every request then stalled for the busy
timeout and failed with "database is locked".)"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from services import free_port

from server import manage
from server.models import Role
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
THREADS, CONCURRENCY = 8, 6
CLIENTS, BEATS = 40, 5


@pytest.fixture(params=["admission limit", "no admission limit"])
def server(settings: Settings, request: pytest.FixtureRequest) -> Iterator[str]:
    """Either way no writer may fail: without uvicorn's limit the requests outnumber the
    threads, which only the lock being taken on the route's own thread survives."""
    port = free_port()
    limit = (["--limit-concurrency", str(CONCURRENCY)] if request.param == "admission limit"
             else [])
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(settings.data_dir),
           "ROBOCOPILOT_DATABASE_URL": settings.sqlalchemy_url,
           "ROBOCOPILOT_WORKER_THREADS": str(THREADS),
           "ROBOCOPILOT_MAX_CONCURRENCY": str(CONCURRENCY)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "server.app:create_app", "--factory", "--host",
         "127.0.0.1", "--port", str(port), "--log-level", "warning", "--no-access-log",
         *limit], cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}/api/v1"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, "server did not start"
            time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_many_concurrent_writers_all_succeed_on_a_small_thread_pool(
        server: str, settings: Settings) -> None:
    token = manage.create_token(settings, Role.CONTROL, "load-control")
    headers = {"Authorization": f"Bearer {token}"}
    robot = httpx.post(f"{server}/robots", json={"name": "load-1", "backend": "sim"},
                       headers=headers).json()
    answers: Counter[int] = Counter()
    lock = threading.Lock()
    go = threading.Barrier(CLIENTS)

    def client(k: int) -> None:
        with httpx.Client(headers=headers, timeout=60) as c:
            go.wait()
            for beat in range(BEATS):
                while True:  # 503 beyond the admitted concurrency: come back, as clients do
                    r = c.post(f"{server}/robots/{robot['id']}/heartbeat",
                               json={"mode": "policy", "in_control": "policy",
                                     "loop_hz": float(k * BEATS + beat)})
                    with lock:
                        answers[r.status_code] += 1
                    if r.status_code != 503:
                        break
                    time.sleep(0.02)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert answers[200] == CLIENTS * BEATS, answers
    assert set(answers) <= {200, 503}, answers
