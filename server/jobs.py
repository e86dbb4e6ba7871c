"""The training queue on the database: finds and locks rows, applies server.queue.

Each function runs one short transaction of its own from a `writing` session, so on
SQLite it holds the single write lock from the start and on PostgreSQL it locks the rows
it reads (FOR UPDATE; claims skip rows another worker holds).

Expiry is applied whenever a job is touched or read, not only when someone claims: a
running job whose lease ran out goes back to the queue (or fails, out of attempts) before
anything else happens to it, so what a reader sees is always true."""

from __future__ import annotations

import secrets
from collections.abc import Callable
from datetime import datetime
from typing import Any

from sqlalchemy import exists, select
from sqlalchemy.orm import Session, sessionmaker

from server import queue
from server.db import writing
from server.models import JobStatus, TrainingJob, utcnow

Clock = Callable[[], datetime]


class JobNotFound(LookupError):
    pass


def state_of(job: TrainingJob) -> queue.JobState:
    return queue.JobState(status=JobStatus(job.status), attempts=job.attempts,
                          max_attempts=job.max_attempts, run_after=job.run_after,
                          worker=job.worker, lease_expires_at=job.lease_expires_at,
                          cancel_requested=job.cancel_requested, log_tail=job.log_tail,
                          lease_hash=job.lease_token_hash, lease_holder=job.lease_holder,
                          curve=tuple(job.curve or ()))


def _apply(job: TrainingJob, changes: queue.Changes) -> None:
    for key, value in changes.items():
        setattr(job, key, value)


class JobStore:
    def __init__(self, factory: sessionmaker[Session], policy: queue.QueuePolicy,
                 clock: Clock = utcnow) -> None:
        self.factory, self.policy, self.clock = factory, policy, clock

    def _locked(self, session: Session, job_id: str) -> TrainingJob:
        job = session.scalar(select(TrainingJob).where(TrainingJob.id == job_id)
                             .with_for_update())
        if job is None:
            raise JobNotFound(job_id)
        return job

    def _transition(self, job_id: str,
                    decide: Callable[[queue.JobState, datetime], queue.Changes]
                    ) -> TrainingJob:
        with writing(self.factory) as session:
            job = self._locked(session, job_id)
            now = self.clock()
            state = state_of(job)
            if queue.is_expired(state, now):
                # The expiry is stored even when the caller is refused for it.
                _apply(job, queue.expire(state, now, self.policy))
                session.commit()
                state = state_of(job)
            _apply(job, decide(state, now))
            session.commit()
            return job

    def reclaim_expired(self, session: Session, now: datetime) -> int:
        expired = session.scalars(
            select(TrainingJob).where(TrainingJob.status == JobStatus.RUNNING,
                                      TrainingJob.lease_expires_at <= now)
            .with_for_update(skip_locked=True)).all()
        for job in expired:
            _apply(job, queue.expire(state_of(job), now, self.policy))
        return len(expired)

    def sweep(self) -> int:
        """Apply every expiry that is due (before a read); a cheap read when none is."""
        now = self.clock()
        with self.factory() as session:
            due = session.scalar(select(exists().where(
                TrainingJob.status == JobStatus.RUNNING, TrainingJob.lease_expires_at <= now)))
        if not due:
            return 0
        with writing(self.factory) as session:
            n = self.reclaim_expired(session, self.clock())
            session.commit()
            return n

    def claim(self, worker: str, holder: str, kinds: list[str] | None = None
              ) -> tuple[TrainingJob, str] | None:
        """The best runnable job, now leased to ``holder`` (the claiming credential's id)
        and shown as held by ``worker``, with its lease token; None if none waits."""
        with writing(self.factory) as session:
            now = self.clock()
            self.reclaim_expired(session, now)
            session.flush()
            query = (select(TrainingJob)
                     .where(TrainingJob.status == JobStatus.QUEUED,
                            TrainingJob.run_after <= now,
                            TrainingJob.cancel_requested.is_(False))
                     .order_by(TrainingJob.priority.desc(), TrainingJob.created_at,
                               TrainingJob.id)
                     .limit(1).with_for_update(skip_locked=True))
            if kinds:
                query = query.where(TrainingJob.kind.in_(kinds))
            job = session.scalar(query)
            token = secrets.token_urlsafe(32)
            if job is not None:
                _apply(job, queue.claim(state_of(job), worker, queue.Lease(token, holder), now,
                                        self.policy))
            session.commit()
            return None if job is None else (job, token)

    def heartbeat(self, job_id: str, lease: queue.Lease, progress: float | None, log: str,
                  points: list[dict[str, Any]] | None = None) -> TrainingJob:
        return self._transition(job_id, lambda s, now: queue.heartbeat(
            s, lease, now, self.policy, progress, log, points or ()))

    def complete(self, job_id: str, lease: queue.Lease, result: dict[str, Any]) -> TrainingJob:
        return self._transition(job_id, lambda s, now: queue.complete(s, lease, result, now))

    def fail(self, job_id: str, lease: queue.Lease, error: str, retryable: bool
             ) -> TrainingJob:
        return self._transition(job_id, lambda s, now: queue.fail(
            s, lease, error, now, self.policy, retryable))

    def cancel(self, job_id: str) -> TrainingJob:
        return self._transition(job_id, lambda s, now: queue.cancel(s, now))
