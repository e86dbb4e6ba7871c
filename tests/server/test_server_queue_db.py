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


def claim(store: JobStore, worker: str, holder: str | None = None
          ) -> tuple[TrainingJob, queue.Lease] | None:
    """A claim by ``worker`` on a credential of its own (``holder``, default its name)."""
    holder = holder or worker
    got = store.claim(worker, holder)
    return None if got is None else (got[0], queue.Lease(got[1], holder))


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
        while (got := claim(store, name)) is not None:
            with lock:
                claimed.append(got[0].id)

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
    assert [claim(store, "w")[0].id, claim(store, "w")[0].id] == [high, low]  # type: ignore[index]
    assert claim(store, "w") is None


def test_dead_worker_loses_its_lease_and_the_result_is_recorded_once(store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    first = claim(clocked, "dead")
    assert first is not None and first[0].attempts == 1
    assert claim(clocked, "other") is None  # leased
    now[0] += timedelta(seconds=31)
    second = claim(clocked, "alive")
    assert second is not None and second[0].id == job_id and second[0].attempts == 2
    with pytest.raises(queue.QueueError, match="held by alive"):
        clocked.complete(job_id, first[1], {"from": "dead"})
    with pytest.raises(queue.QueueError, match="another credential"):
        clocked.complete(job_id, queue.Lease(second[1].token, "dead"), {"from": "dead"})
    done = clocked.complete(job_id, second[1], {"from": "alive"})
    assert done.status == JobStatus.SUCCEEDED and done.result == {"from": "alive"}
    with pytest.raises(queue.QueueError):
        clocked.complete(job_id, second[1], {"again": True})
    with store.factory() as session:
        assert session.get(TrainingJob, job_id).result == {"from": "alive"}  # type: ignore[union-attr]


def test_a_late_report_finds_the_lease_expired_and_the_job_back_in_the_queue(
        store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    got = claim(clocked, "slow")
    assert got is not None
    now[0] += timedelta(seconds=31)  # nobody claimed meanwhile: expiry is found on touch
    with pytest.raises(queue.QueueError, match="not running"):
        clocked.heartbeat(job_id, got[1], 0.5, "")
    with pytest.raises(queue.QueueError, match="not running"):
        clocked.complete(job_id, got[1], {"late": True})
    with store.factory() as session:
        job = session.get(TrainingJob, job_id)
        assert job is not None and job.status == JobStatus.QUEUED and job.result is None
        assert job.lease_token_hash is None and "lease expired" in (job.error or "")


def test_a_read_sees_an_expired_lease_as_what_it_is(store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1, max_attempts=1)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    assert claim(clocked, "w") is not None
    assert clocked.sweep() == 0
    now[0] += timedelta(seconds=31)
    assert clocked.sweep() == 1
    with store.factory() as session:
        assert session.get(TrainingJob, job_id).status == JobStatus.FAILED  # type: ignore[union-attr]


def test_heartbeat_keeps_the_lease_and_fail_backs_off(store: JobStore) -> None:
    clear(store)
    job_id = enqueue(store, 1, max_attempts=2)[0]
    now = [utcnow()]
    clocked = JobStore(store.factory, store.policy, clock=lambda: now[0])
    got = claim(clocked, "w")
    assert got is not None
    for _ in range(3):
        now[0] += timedelta(seconds=20)
        clocked.heartbeat(job_id, got[1], 0.5, "epoch\n")
        assert claim(clocked, "thief") is None
    failed = clocked.fail(job_id, got[1], "CUDA OOM", retryable=True)
    assert failed.status == JobStatus.QUEUED and failed.log_tail == "epoch\n" * 3
    assert claim(clocked, "w") is None  # backing off
    now[0] = failed.run_after
    again = claim(clocked, "w")
    assert again is not None
    assert clocked.fail(job_id, again[1], "again", True).status == JobStatus.FAILED


def test_timestamps_are_aware(store: JobStore) -> None:
    clear(store)
    enqueue(store, 1)
    got = claim(store, "w")
    assert got is not None and isinstance(got[0].lease_expires_at, datetime)
    assert got[0].lease_expires_at.tzinfo is not None
