"""Training-queue state transitions, pure: each takes a job's current state and returns the
changes to apply, or raises QueueError. The database adapter (server/jobs.py) only finds,
locks and writes rows; every rule about what may happen lives here.

A claim issues a lease: a random token that only the claiming worker sees (the server keeps
its hash) bound to the credential that claimed. Heartbeats, completions and failures carry
it; any other token, the same token from another credential, or a lease past its expiry is
refused, so a worker that lost its lease (silent too long, the job claimed again) can
neither renew it nor have its result stored.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from server.models import JobStatus

FINISHED = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
LOG_TAIL_CHARS = 8000
CURVE_POINTS = 400  # a job's training curve, thinned beyond this (every step of 100k won't do)
RECENT_POINTS = CURVE_POINTS // 4  # the newest, never thinned: the console's rate and ETA


class QueueError(Exception):
    """A transition the job's state does not allow; the message says why."""


@dataclass(frozen=True)
class Lease:
    """A lease as a holder presents it: the token the claim returned, and the credential
    (API token id) presenting it."""

    token: str
    holder: str

    @property
    def token_hash(self) -> str:
        return hash_lease_token(self.token)


def hash_lease_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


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
    lease_hash: str | None = None  # sha256 of the running attempt's lease token
    lease_holder: str | None = None  # the credential it was issued to
    curve: tuple[dict[str, Any], ...] = ()  # training points: step, total, loss, ...


Changes = dict[str, Any]


def is_claimable(job: JobState, now: datetime) -> bool:
    return job.status is JobStatus.QUEUED and job.run_after <= now and not job.cancel_requested


def is_expired(job: JobState, now: datetime) -> bool:
    return (job.status is JobStatus.RUNNING and job.lease_expires_at is not None
            and job.lease_expires_at <= now)


# A job that stops running keeps no lease: nobody may report on it any more.
_NO_LEASE: Changes = {"lease_expires_at": None, "lease_token_hash": None, "lease_holder": None}


def claim(job: JobState, worker: str, lease: Lease, now: datetime, policy: QueuePolicy
          ) -> Changes:
    """``worker``: the name shown for the holder; ``lease``: the token issued for this
    attempt and the credential it is bound to."""
    if not is_claimable(job, now):
        raise QueueError(f"job is {job.status.value}, not claimable")
    return {"status": JobStatus.RUNNING, "worker": worker, "attempts": job.attempts + 1,
            "lease_expires_at": now + policy.lease, "heartbeat_at": now, "error": None,
            "lease_token_hash": lease.token_hash, "lease_holder": lease.holder}


def expire(job: JobState, now: datetime, policy: QueuePolicy) -> Changes:
    """A worker that stopped heart-beating counts as a failed attempt. The job runs again
    at once: the worker died, not (as far as we know) the job."""
    if not is_expired(job, now):
        raise QueueError("lease has not expired")
    return _failed_attempt(job, f"lease expired (worker {job.worker} silent)", now,
                           timedelta(0))


def _check_holder(job: JobState, lease: Lease, now: datetime) -> None:
    if job.status is not JobStatus.RUNNING:
        raise QueueError(f"job is {job.status.value}, not running")
    if job.lease_hash is None or not hmac.compare_digest(job.lease_hash, lease.token_hash):
        raise QueueError(f"not this job's lease: attempt {job.attempts} is held by "
                         f"{job.worker} (a lease that expired was given to another claim)")
    if job.lease_holder != lease.holder:
        raise QueueError("this lease was issued to another credential")
    if is_expired(job, now):
        raise QueueError("the lease has expired")


def extend_curve(curve: Sequence[dict[str, Any]], points: Sequence[dict[str, Any]],
                 cap: int = CURVE_POINTS, recent: int = RECENT_POINTS) -> list[dict[str, Any]]:
    """The curve with new points (by step; a step reported again replaces the old point),
    at most ``cap`` long: beyond it the older points are thinned, every other one dropped,
    while the first point and the ``recent`` newest are always kept."""
    by_step = {p["step"]: p for p in curve}
    by_step.update({p["step"]: p for p in points})
    out = [by_step[s] for s in sorted(by_step)]
    while len(out) > cap:
        old, new = out[:-recent], out[-recent:]
        out = old[::2] + new
        if len(old[::2]) == len(old):  # nothing left to thin (cap below recent + 1)
            out = out[-cap:]
    return out


def heartbeat(job: JobState, lease: Lease, now: datetime, policy: QueuePolicy,
              progress: float | None = None, log: str = "",
              points: Sequence[dict[str, Any]] = ()) -> Changes:
    """Extends the lease; the answer tells the worker whether to stop (cancel requested).
    ``points``: the training curve's new points (step, total, loss, val_loss, elapsed_s)."""
    _check_holder(job, lease, now)
    changes: Changes = {"lease_expires_at": now + policy.lease, "heartbeat_at": now}
    if progress is not None:
        if not 0.0 <= progress <= 1.0:
            raise QueueError(f"progress must be within [0, 1], got {progress}")
        changes["progress"] = progress
    if log:
        changes["log_tail"] = (job.log_tail + log)[-LOG_TAIL_CHARS:]
    if points:
        changes["curve"] = extend_curve(job.curve, points)
    return changes


def complete(job: JobState, lease: Lease, result: dict[str, Any], now: datetime) -> Changes:
    """The one transition that records a result; a second call finds the job finished."""
    _check_holder(job, lease, now)
    if job.cancel_requested:
        return {"status": JobStatus.CANCELLED, "finished_at": now, **_NO_LEASE}
    return {"status": JobStatus.SUCCEEDED, "result": result, "progress": 1.0,
            "finished_at": now, **_NO_LEASE}


def fail(job: JobState, lease: Lease, error: str, now: datetime, policy: QueuePolicy,
         retryable: bool = True) -> Changes:
    _check_holder(job, lease, now)
    if job.cancel_requested:
        return {"status": JobStatus.CANCELLED, "error": error, "finished_at": now,
                **_NO_LEASE}
    if not retryable:
        return {"status": JobStatus.FAILED, "error": error, "finished_at": now, **_NO_LEASE}
    return _failed_attempt(job, error, now, policy.retry_delay(job.attempts))


def _failed_attempt(job: JobState, error: str, now: datetime, delay: timedelta) -> Changes:
    if job.attempts >= job.max_attempts:
        return {"status": JobStatus.FAILED, "error": error, "finished_at": now, **_NO_LEASE}
    return {"status": JobStatus.QUEUED, "error": error, "worker": None,
            "run_after": now + delay, **_NO_LEASE}


def cancel(job: JobState, now: datetime) -> Changes:
    """A queued job stops at once; a running one is told at its next heartbeat."""
    if job.status in FINISHED:
        raise QueueError(f"job already {job.status.value}")
    if job.status is JobStatus.QUEUED:
        return {"status": JobStatus.CANCELLED, "cancel_requested": True, "finished_at": now}
    return {"cancel_requested": True}
