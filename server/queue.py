"""Training-queue state transitions, pure: each takes a job's current state and returns the
changes to apply, or raises QueueError. The database adapter (server/jobs.py) only finds,
locks and writes rows; every rule about what may happen lives here."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from server.models import JobStatus

FINISHED = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
LOG_TAIL_CHARS = 8000


class QueueError(Exception):
    """A transition the job's state does not allow; the message says why."""


@dataclass(frozen=True)
class QueuePolicy:
    lease: timedelta = timedelta(seconds=60)
    backoff: timedelta = timedelta(seconds=10)
    backoff_max: timedelta = timedelta(minutes=15)

    def retry_delay(self, attempt: int) -> timedelta:
        """Exponential: backoff, 2*backoff, 4*backoff, ... after attempt 1, 2, 3, ..."""
        return min(self.backoff * 2 ** max(0, attempt - 1), self.backoff_max)


@dataclass(frozen=True)
class JobState:
    status: JobStatus
    attempts: int
    max_attempts: int
    run_after: datetime
    worker: str | None
    lease_expires_at: datetime | None
    cancel_requested: bool
    log_tail: str = ""


Changes = dict[str, Any]


def is_claimable(job: JobState, now: datetime) -> bool:
    return job.status is JobStatus.QUEUED and job.run_after <= now and not job.cancel_requested


def is_expired(job: JobState, now: datetime) -> bool:
    return (job.status is JobStatus.RUNNING and job.lease_expires_at is not None
            and job.lease_expires_at <= now)


def claim(job: JobState, worker: str, now: datetime, policy: QueuePolicy) -> Changes:
    if not is_claimable(job, now):
        raise QueueError(f"job is {job.status.value}, not claimable")
    return {"status": JobStatus.RUNNING, "worker": worker, "attempts": job.attempts + 1,
            "lease_expires_at": now + policy.lease, "heartbeat_at": now, "error": None}


def expire(job: JobState, now: datetime, policy: QueuePolicy) -> Changes:
    """A worker that stopped heart-beating counts as a failed attempt. The job runs again
    at once: the worker died, not (as far as we know) the job."""
    if not is_expired(job, now):
        raise QueueError("lease has not expired")
    return _failed_attempt(job, f"lease expired (worker {job.worker} silent)", now,
                           timedelta(0))


def _check_holder(job: JobState, worker: str, attempt: int) -> None:
    if job.status is not JobStatus.RUNNING:
        raise QueueError(f"job is {job.status.value}, not running")
    if job.worker != worker or job.attempts != attempt:
        raise QueueError(f"lease is held by {job.worker} (attempt {job.attempts}), not by "
                         f"{worker} (attempt {attempt})")


def heartbeat(job: JobState, worker: str, attempt: int, now: datetime, policy: QueuePolicy,
              progress: float | None = None, log: str = "") -> Changes:
    """Extends the lease; the answer tells the worker whether to stop (cancel requested)."""
    _check_holder(job, worker, attempt)
    changes: Changes = {"lease_expires_at": now + policy.lease, "heartbeat_at": now}
    if progress is not None:
        if not 0.0 <= progress <= 1.0:
            raise QueueError(f"progress must be within [0, 1], got {progress}")
        changes["progress"] = progress
    if log:
        changes["log_tail"] = (job.log_tail + log)[-LOG_TAIL_CHARS:]
    return changes


def complete(job: JobState, worker: str, attempt: int, result: dict[str, Any],
             now: datetime) -> Changes:
    """The one transition that records a result; a second call finds the job finished."""
    _check_holder(job, worker, attempt)
    if job.cancel_requested:
        return {"status": JobStatus.CANCELLED, "finished_at": now, "lease_expires_at": None}
    return {"status": JobStatus.SUCCEEDED, "result": result, "progress": 1.0,
            "finished_at": now, "lease_expires_at": None}


def fail(job: JobState, worker: str, attempt: int, error: str, now: datetime,
         policy: QueuePolicy, retryable: bool = True) -> Changes:
    _check_holder(job, worker, attempt)
    if job.cancel_requested:
        return {"status": JobStatus.CANCELLED, "error": error, "finished_at": now,
                "lease_expires_at": None}
    if not retryable:
        return {"status": JobStatus.FAILED, "error": error, "finished_at": now,
                "lease_expires_at": None}
    return _failed_attempt(job, error, now, policy.retry_delay(job.attempts))


def _failed_attempt(job: JobState, error: str, now: datetime, delay: timedelta) -> Changes:
    if job.attempts >= job.max_attempts:
        return {"status": JobStatus.FAILED, "error": error, "finished_at": now,
                "lease_expires_at": None}
    return {"status": JobStatus.QUEUED, "error": error, "worker": None,
            "lease_expires_at": None, "run_after": now + delay}


def cancel(job: JobState, now: datetime) -> Changes:
    """A queued job stops at once; a running one is told at its next heartbeat."""
    if job.status in FINISHED:
        raise QueueError(f"job already {job.status.value}")
    if job.status is JobStatus.QUEUED:
        return {"status": JobStatus.CANCELLED, "cancel_requested": True, "finished_at": now}
    return {"cancel_requested": True}
