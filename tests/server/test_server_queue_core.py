"""The pure queue transitions, without a database."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

from server import queue
from server.models import JobStatus

T0 = datetime(2025, 1, 1, tzinfo=UTC)
POLICY = queue.QueuePolicy(lease=timedelta(seconds=30), backoff=timedelta(seconds=10),
                           backoff_max=timedelta(seconds=60))


def queued(**kw: object) -> queue.JobState:
    base = queue.JobState(status=JobStatus.QUEUED, attempts=0, max_attempts=3, run_after=T0,
                          worker=None, lease_expires_at=None, cancel_requested=False)
    return replace(base, **kw)  # type: ignore[arg-type]


RENAMED = {"lease_token_hash": "lease_hash"}  # column name -> JobState field
W1, W2 = queue.Lease("token-1", "cred-1"), queue.Lease("token-2", "cred-2")


def apply(job: queue.JobState, changes: queue.Changes) -> queue.JobState:
    changes = {RENAMED.get(k, k): v for k, v in changes.items()}
    return replace(job, **{k: v for k, v in changes.items()
                           if k in queue.JobState.__dataclass_fields__})


def claimed(job: queue.JobState | None = None, lease: queue.Lease = W1, worker: str = "w1",
            now: datetime = T0) -> queue.JobState:
    job = job or queued()
    return apply(job, queue.claim(job, worker, lease, now, POLICY))


def test_claim_leases_and_counts_the_attempt() -> None:
    job = claimed()
    assert (job.status, job.worker, job.attempts) == (JobStatus.RUNNING, "w1", 1)
    assert job.lease_expires_at == T0 + POLICY.lease
    assert job.lease_hash == W1.token_hash != "token-1"  # only the hash is kept
    assert job.lease_holder == "cred-1"
    with pytest.raises(queue.QueueError, match="not claimable"):
        queue.claim(job, "w2", W2, T0, POLICY)


def test_not_claimable_before_run_after_or_when_cancelled() -> None:
    assert not queue.is_claimable(queued(run_after=T0 + timedelta(seconds=1)), T0)
    assert not queue.is_claimable(queued(cancel_requested=True), T0)


def test_only_the_lease_holder_may_report() -> None:
    job = claimed()
    with pytest.raises(queue.QueueError, match="not this job's lease: attempt 1 is held by w1"):
        queue.heartbeat(job, W2, T0, POLICY)
    with pytest.raises(queue.QueueError, match="issued to another credential"):
        queue.complete(job, queue.Lease("token-1", "cred-2"), {}, T0)  # a token seen, reused
    later = T0 + timedelta(seconds=20)
    assert queue.heartbeat(job, W1, later, POLICY)["lease_expires_at"] == later + POLICY.lease
    with pytest.raises(queue.QueueError, match="progress"):
        queue.heartbeat(job, W1, T0, POLICY, progress=1.5)


def test_an_expired_lease_cannot_be_renewed_or_completed() -> None:
    job = claimed()
    late = T0 + POLICY.lease
    for report in (lambda: queue.heartbeat(job, W1, late, POLICY),
                   lambda: queue.complete(job, W1, {}, late),
                   lambda: queue.fail(job, W1, "x", late, POLICY)):
        with pytest.raises(queue.QueueError, match="expired"):
            report()


def test_a_reclaimed_job_refuses_its_old_holder() -> None:
    job = claimed()
    requeued = apply(job, queue.expire(job, T0 + POLICY.lease, POLICY))
    assert requeued.lease_hash is None and requeued.lease_holder is None
    again = claimed(requeued, W2, "w2", T0 + POLICY.lease)
    with pytest.raises(queue.QueueError, match="held by w2"):
        queue.complete(again, W1, {"from": "w1"}, T0 + POLICY.lease)
    assert queue.complete(again, W2, {}, T0 + POLICY.lease)["status"] is JobStatus.SUCCEEDED


def test_complete_once() -> None:
    job = claimed()
    done = apply(job, queue.complete(job, W1, {"policy_id": "p"}, T0))
    assert done.status is JobStatus.SUCCEEDED and done.lease_hash is None
    with pytest.raises(queue.QueueError, match="succeeded"):
        queue.complete(done, W1, {}, T0)


def test_fail_retries_with_exponential_backoff_then_fails() -> None:
    job, delays = queued(), []
    for attempt in range(1, 4):
        job = claimed(job, W1, "w", job.run_after)
        now = job.run_after
        assert job.attempts == attempt
        job = apply(job, queue.fail(job, W1, "boom", now, POLICY))
        if job.status is JobStatus.QUEUED:
            delays.append(job.run_after - now)
    assert delays == [timedelta(seconds=10), timedelta(seconds=20)]
    assert job.status is JobStatus.FAILED
    assert POLICY.retry_delay(10) == POLICY.backoff_max


def test_expired_lease_requeues_or_fails_when_out_of_attempts() -> None:
    job = claimed(queued(max_attempts=1))
    with pytest.raises(queue.QueueError):
        queue.expire(job, T0, POLICY)
    assert queue.expire(job, T0 + POLICY.lease, POLICY)["status"] is JobStatus.FAILED
    job2 = claimed()
    assert queue.expire(job2, T0 + POLICY.lease, POLICY)["status"] is JobStatus.QUEUED


def test_cancel() -> None:
    assert queue.cancel(queued(), T0)["status"] is JobStatus.CANCELLED
    running = claimed()
    flagged = apply(running, queue.cancel(running, T0))
    assert flagged.status is JobStatus.RUNNING and flagged.cancel_requested
    assert queue.complete(flagged, W1, {}, T0)["status"] is JobStatus.CANCELLED
    with pytest.raises(queue.QueueError, match="already"):
        queue.cancel(replace(running, status=JobStatus.FAILED), T0)


def test_heartbeat_points_extend_the_training_curve() -> None:
    job = claimed()
    points = [{"step": s, "total": 10, "loss": 1.0 / s, "val_loss": None, "elapsed_s": s}
              for s in (1, 2, 3)]
    after = apply(job, queue.heartbeat(job, W1, T0, POLICY, points=points))
    assert [p["step"] for p in after.curve] == [1, 2, 3]
    again = queue.heartbeat(after, W1, T0, POLICY, points=[{**points[2], "loss": 9.0}])
    assert [p["loss"] for p in again["curve"]] == [1.0, 0.5, 9.0]  # a step again replaces it
    assert "curve" not in queue.heartbeat(after, W1, T0, POLICY)  # no points, no change


@given(st.lists(st.lists(st.integers(0, 100_000), max_size=300), max_size=20),
       st.integers(5, 50), st.integers(1, 40))
def test_the_curve_stays_bounded_and_keeps_its_ends(batches: list[list[int]], cap: int,
                                                    recent: int) -> None:
    recent = min(recent, cap - 1)
    curve: list[dict[str, object]] = []
    seen: set[int] = set()
    for batch in batches:
        curve = queue.extend_curve(curve, [{"step": s} for s in batch], cap, recent)
        seen |= set(batch)
        steps = [p["step"] for p in curve]
        assert len(steps) <= cap and steps == sorted(set(steps))
        assert set(steps) <= seen
        if seen:
            assert steps[-1] == max(seen)  # the newest point is always there
            newest = sorted(seen)[-min(recent, len(seen)):]
            assert set(newest) <= set(steps)  # and the recent ones, for the rate
