"""Leases against a random schedule of claims, heartbeats, expiries, re-claims, completions
and cancels, on real SQLite and PostgreSQL (hypothesis state machine).

The model keeps what the queue promises: at most one live lease per job; a report is
accepted exactly when it carries the job's live lease from the credential it was issued
to; a job is completed at most once, by its holder; and what a reader sees after the
expiries are applied is true (a running job is held by a live lease)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test

from server import queue
from server.db import make_engine, session_factory
from server.jobs import JobStore
from server.models import JobKind, JobStatus, TrainingJob, utcnow
from server.settings import Settings

LEASE = timedelta(seconds=30)
WORKERS = ("w1", "w2", "w3")
JOBS = 3


@dataclass
class Held:
    lease: queue.Lease
    expires: datetime


class LeaseMachine(RuleBasedStateMachine):
    store: JobStore  # set by the test, once per database

    def __init__(self) -> None:
        super().__init__()
        with self.store.factory() as session:
            session.query(TrainingJob).delete()
            jobs = [TrainingJob(kind=JobKind.FROM_SCRATCH, created_by="t", max_attempts=3)
                    for _ in range(JOBS)]
            session.add_all(jobs)
            session.commit()
            self.ids = [j.id for j in jobs]
        self.now = utcnow()
        self.jobs = JobStore(self.store.factory, self.store.policy, clock=lambda: self.now)
        self.issued: list[tuple[str, queue.Lease]] = []  # every lease ever handed out
        self.live: dict[str, Held] = {}  # job -> its lease, while the model says it runs
        self.completed_by: dict[str, str] = {}  # job -> the token that completed it
        self.cancel_requested: set[str] = set()

    def _live(self, job_id: str) -> Held | None:
        held = self.live.get(job_id)
        if held is not None and held.expires <= self.now:
            return None
        return held

    def _presented(self, data: st.DataObject) -> tuple[str, queue.Lease]:
        """A lease some holder presents: one ever issued (perhaps stale), the same token
        from another credential, or one never issued."""
        kind = data.draw(st.sampled_from(["issued", "borrowed", "forged"]))
        if kind == "forged" or not self.issued:
            return data.draw(st.sampled_from(self.ids)), queue.Lease("forged-token", "w1")
        job_id, lease = data.draw(st.sampled_from(self.issued))
        if kind == "borrowed":
            lease = queue.Lease(lease.token, "intruder")
        return job_id, lease

    def _accepted(self, job_id: str, lease: queue.Lease) -> bool:
        held = self._live(job_id)
        return held is not None and held.lease == lease

    @rule(worker=st.sampled_from(WORKERS))
    def claim(self, worker: str) -> None:
        got = self.jobs.claim(worker, worker)
        if got is None:
            return
        job, token = got
        assert self._live(job.id) is None, "a job with a live lease was claimed again"
        lease = queue.Lease(token, worker)
        self.issued.append((job.id, lease))
        self.live[job.id] = Held(lease, self.now + LEASE)

    @rule(seconds=st.sampled_from([1, 10, 29, 31, 60]))
    def wait(self, seconds: int) -> None:
        self.now += timedelta(seconds=seconds)

    @rule(data=st.data())
    def heartbeat(self, data: st.DataObject) -> None:
        job_id, lease = self._presented(data)
        expected = self._accepted(job_id, lease)
        try:
            self.jobs.heartbeat(job_id, lease, 0.5, "")
        except queue.QueueError:
            assert not expected, "the live lease's heartbeat was refused"
            return
        assert expected, "a heartbeat without the live lease was accepted"
        self.live[job_id] = Held(lease, self.now + LEASE)

    @rule(data=st.data())
    def complete(self, data: st.DataObject) -> None:
        job_id, lease = self._presented(data)
        expected = self._accepted(job_id, lease)
        try:
            job = self.jobs.complete(job_id, lease, {"by": lease.token})
        except queue.QueueError:
            assert not expected, "the live lease's completion was refused"
            return
        assert expected, "a completion without the live lease was accepted"
        assert job_id not in self.completed_by, "a job was completed twice"
        del self.live[job_id]
        if job_id in self.cancel_requested:
            assert job.status == JobStatus.CANCELLED
        else:
            assert job.status == JobStatus.SUCCEEDED
            self.completed_by[job_id] = lease.token

    @rule(data=st.data(), retryable=st.booleans())
    def fail(self, data: st.DataObject, retryable: bool) -> None:
        job_id, lease = self._presented(data)
        expected = self._accepted(job_id, lease)
        try:
            self.jobs.fail(job_id, lease, "boom", retryable)
        except queue.QueueError:
            assert not expected, "the live lease's failure was refused"
            return
        assert expected, "a failure without the live lease was accepted"
        del self.live[job_id]

    @rule(job=st.integers(0, JOBS - 1))
    def cancel(self, job: int) -> None:
        job_id = self.ids[job]
        try:
            out = self.jobs.cancel(job_id)
        except queue.QueueError:
            return  # already finished
        self.cancel_requested.add(job_id)
        if out.status != JobStatus.RUNNING:
            self.live.pop(job_id, None)

    @invariant()
    def readers_see_the_truth(self) -> None:
        self.jobs.sweep()
        with self.store.factory() as session:
            for job in session.query(TrainingJob).all():
                held = self._live(job.id)
                if job.status == JobStatus.RUNNING:
                    assert held is not None, "a job reads running with no live lease"
                    assert job.lease_token_hash == held.lease.token_hash
                    assert job.lease_holder == held.lease.holder
                else:
                    assert job.lease_token_hash is None and job.lease_holder is None
                if job.status == JobStatus.SUCCEEDED:
                    assert job.result == {"by": self.completed_by[job.id]}
                else:
                    assert job.id not in self.completed_by


@pytest.fixture(scope="module")
def store(settings: Settings):  # type: ignore[no-untyped-def]
    engine = make_engine(settings.sqlalchemy_url)
    yield JobStore(session_factory(engine), queue.QueuePolicy(lease=LEASE))
    engine.dispose()


def test_leases_hold_under_any_schedule(store: JobStore) -> None:
    LeaseMachine.store = store
    run_state_machine_as_test(LeaseMachine, settings=settings(
        max_examples=30, stateful_step_count=40, deadline=None,
        suppress_health_check=[HealthCheck.too_slow]))
