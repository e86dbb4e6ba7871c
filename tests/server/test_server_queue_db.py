"""The queue adapter on real SQLite and PostgreSQL: concurrent claims, lease expiry."""

from __future__ import annotations

import threading
from collections import Counter
from datetime import datetime, timedelta

import pytest
from sqlalchemy import func, select

from server import queue
from server.db import make_engine, session_factory
from server.jobs import JobStore
from server.models import JobKind, JobStatus, TrainingJob, utcnow
from server.settings import Settings


@pytest.fixture(scope="module")
def store(settings: Settings):  # type: ignore[no-untyped-def]
    engine = make_engine(settings.sqlalchemy_url)
    yield JobStore(session_factory(engine), queue.QueuePolicy(lease=timedelta(seconds=30)))
    engine.dispose()


def enqueue(store: JobStore, n: int, **kw: object) -> list[str]:
    with store.factory() as session:
        jobs = [TrainingJob(kind=JobKind.FROM_SCRATCH, created_by="t", **kw) for _ in range(n)]
        session.add_all(jobs)
        session.commit()
        return [j.id for j in jobs]


def clear(store: JobStore) -> None:
    with store.factory() as session:
        session.query(TrainingJob).delete()
        session.commit()


def test_concurrent_claims_never_share_a_job(store: JobStore) -> None:
    clear(store)
    ids = set(enqueue(store, 60))
    claimed: list[str] = []
    lock, barrier = threading.Lock(), threading.Barrier(8)

    def worker(name: str) -> None:
        barrier.wait()
        while (job := store.claim(name)) is not None:
            with lock:
                claimed.append(job.id)

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert Counter(claimed).most_common(1)[0][1] == 1
    assert set(claimed) == ids
    with store.factory() as session:
        assert session.scalar(select(func.count()).where(
            TrainingJob.status == JobStatus.RUNNING)) == 60


def test_priority_then_age_order(store: JobStore) -> None:
    clear(store)
    low = enqueue(store, 1, priority=0)[0]
    high = enqueue(store, 1, priority=5)[0]
    assert [store.claim("w").id, store.claim("w").id] == [high, low]  # type: ignore[union-attr]
    assert store.claim("w") is None


def test_dead_worker_loses_its_lease_and_the_result_is_recorded_once(store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    first = clocked.claim("dead")
    assert first is not None and first.attempts == 1
    assert clocked.claim("other") is None  # leased
    now[0] += timedelta(seconds=31)
    second = clocked.claim("alive")
    assert second is not None and second.id == job_id and second.attempts == 2
    with pytest.raises(queue.QueueError, match="held by alive"):
        clocked.complete(job_id, "dead", 1, {"from": "dead"})
    done = clocked.complete(job_id, "alive", 2, {"from": "alive"})
    assert done.status == JobStatus.SUCCEEDED and done.result == {"from": "alive"}
    with pytest.raises(queue.QueueError):
        clocked.complete(job_id, "alive", 2, {"again": True})
    with store.factory() as session:
        assert session.get(TrainingJob, job_id).result == {"from": "alive"}  # type: ignore[union-attr]


def test_heartbeat_keeps_the_lease_and_fail_backs_off(store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1, max_attempts=2)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    assert clocked.claim("w") is not None
    for _ in range(3):
        now[0] += timedelta(seconds=20)
        clocked.heartbeat(job_id, "w", 1, 0.5, "epoch\n")
        assert clocked.claim("thief") is None
    failed = clocked.fail(job_id, "w", 1, "CUDA OOM", retryable=True)
    assert failed.status == JobStatus.QUEUED and failed.log_tail == "epoch\n" * 3
    assert clocked.claim("w") is None  # backing off
    now[0] = failed.run_after
    assert clocked.claim("w") is not None
    assert clocked.fail(job_id, "w", 2, "again", True).status == JobStatus.FAILED


def test_timestamps_are_aware(store: JobStore) -> None:
    clear(store)
    enqueue(store, 1)
    job = store.claim("w")
    assert job is not None and isinstance(job.lease_expires_at, datetime)
    assert job.lease_expires_at.tzinfo is not None
