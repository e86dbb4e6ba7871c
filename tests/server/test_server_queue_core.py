"""The pure queue transitions, without a database."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta

import pytest

from server import queue
from server.models import JobStatus

T0 = datetime(2025, 1, 1, tzinfo=UTC)
POLICY = queue.QueuePolicy(lease=timedelta(seconds=30), backoff=timedelta(seconds=10),
                           backoff_max=timedelta(seconds=60))


def queued(**kw: object) -> queue.JobState:
    base = queue.JobState(status=JobStatus.QUEUED, attempts=0, max_attempts=3, run_after=T0,
                          worker=None, lease_expires_at=None, cancel_requested=False)
    return replace(base, **kw)  # type: ignore[arg-type]


def apply(job: queue.JobState, changes: queue.Changes) -> queue.JobState:
    return replace(job, **{k: v for k, v in changes.items()
                           if k in queue.JobState.__dataclass_fields__})


def test_claim_leases_and_counts_the_attempt() -> None:
    job = apply(queued(), queue.claim(queued(), "w1", T0, POLICY))
    assert (job.status, job.worker, job.attempts) == (JobStatus.RUNNING, "w1", 1)
    assert job.lease_expires_at == T0 + POLICY.lease
    with pytest.raises(queue.QueueError, match="not claimable"):
        queue.claim(job, "w2", T0, POLICY)


def test_not_claimable_before_run_after_or_when_cancelled() -> None:
    assert not queue.is_claimable(queued(run_after=T0 + timedelta(seconds=1)), T0)
    assert not queue.is_claimable(queued(cancel_requested=True), T0)


def test_only_the_lease_holder_may_report() -> None:
    job = apply(queued(), queue.claim(queued(), "w1", T0, POLICY))
    with pytest.raises(queue.QueueError, match="held by w1"):
        queue.heartbeat(job, "w2", 1, T0, POLICY)
    with pytest.raises(queue.QueueError, match="attempt 1"):
        queue.complete(job, "w1", 2, {}, T0)
    later = T0 + timedelta(seconds=20)
    assert queue.heartbeat(job, "w1", 1, later, POLICY)["lease_expires_at"] == later + \
        POLICY.lease
    with pytest.raises(queue.QueueError, match="progress"):
        queue.heartbeat(job, "w1", 1, T0, POLICY, progress=1.5)


def test_complete_once() -> None:
    job = apply(queued(), queue.claim(queued(), "w1", T0, POLICY))
    done = apply(job, queue.complete(job, "w1", 1, {"policy_id": "p"}, T0))
    assert done.status is JobStatus.SUCCEEDED
    with pytest.raises(queue.QueueError, match="succeeded"):
        queue.complete(done, "w1", 1, {}, T0)


def test_fail_retries_with_exponential_backoff_then_fails() -> None:
    job, delays = queued(), []
    for attempt in range(1, 4):
        job = apply(job, queue.claim(job, "w", job.run_after, POLICY))
        now = job.run_after
        job = apply(job, queue.fail(job, "w", attempt, "boom", now, POLICY))
        if job.status is JobStatus.QUEUED:
            delays.append(job.run_after - now)
    assert delays == [timedelta(seconds=10), timedelta(seconds=20)]
    assert job.status is JobStatus.FAILED
    assert POLICY.retry_delay(10) == POLICY.backoff_max


def test_expired_lease_requeues_or_fails_when_out_of_attempts() -> None:
    job = apply(queued(max_attempts=1), queue.claim(queued(max_attempts=1), "w", T0, POLICY))
    with pytest.raises(queue.QueueError):
        queue.expire(job, T0, POLICY)
    assert queue.expire(job, T0 + POLICY.lease, POLICY)["status"] is JobStatus.FAILED
    job2 = apply(queued(), queue.claim(queued(), "w", T0, POLICY))
    assert queue.expire(job2, T0 + POLICY.lease, POLICY)["status"] is JobStatus.QUEUED


def test_cancel() -> None:
    assert queue.cancel(queued(), T0)["status"] is JobStatus.CANCELLED
    running = apply(queued(), queue.claim(queued(), "w", T0, POLICY))
    flagged = apply(running, queue.cancel(running, T0))
    assert flagged.status is JobStatus.RUNNING and flagged.cancel_requested
    assert queue.complete(flagged, "w", 1, {}, T0)["status"] is JobStatus.CANCELLED
    with pytest.raises(queue.QueueError, match="already"):
        queue.cancel(replace(running, status=JobStatus.FAILED), T0)
