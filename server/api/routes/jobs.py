"""The training queue over HTTP: operators enqueue and cancel, workers claim and report."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import select

from server.api.deps import (
    BrokerDep,
    JobsDep,
    OperatorRole,
    Reader,
    SessionDep,
    WorkerRole,
    WriteSessionDep,
    not_found,
    unprocessable,
)
from server.api.schemas import Claim, Complete, Fail, Heartbeat, JobCreate, JobOut
from server.models import JobKind, JobStatus, Policy, TeachingSession, TrainingJob

router = APIRouter(tags=["jobs"])


def _publish(broker: BrokerDep, job: TrainingJob) -> JobOut:
    out = JobOut.model_validate(job)
    broker.publish("job", out.model_dump(mode="json"))
    return out


@router.post("/jobs", status_code=status.HTTP_201_CREATED, summary="enqueue a job")
def enqueue(body: JobCreate, session: WriteSessionDep, who: OperatorRole, broker: BrokerDep
            ) -> JobOut:
    if body.session_id is not None and session.get(TeachingSession, body.session_id) is None:
        raise unprocessable(f"session {body.session_id} does not exist")
    if body.kind is not JobKind.FROM_SCRATCH and body.base_policy_id is None:
        raise unprocessable(f"a {body.kind.value} job needs base_policy_id")
    if body.base_policy_id is not None and session.get(Policy, body.base_policy_id) is None:
        raise unprocessable(f"policy {body.base_policy_id} does not exist")
    job = TrainingJob(kind=body.kind, session_id=body.session_id,
                      base_policy_id=body.base_policy_id, params=body.params,
                      priority=body.priority, max_attempts=body.max_attempts,
                      created_by=who.name)
    session.add(job)
    session.commit()
    return _publish(broker, job)


@router.get("/jobs")
def list_jobs(session: SessionDep, _: Reader,
              job_status: Annotated[JobStatus | None, Query(alias="status")] = None,
              limit: Annotated[int, Query(ge=1, le=10_000)] = 1000) -> list[JobOut]:
    query = select(TrainingJob).order_by(TrainingJob.created_at.desc()).limit(limit)
    if job_status is not None:
        query = query.where(TrainingJob.status == job_status)
    return [JobOut.model_validate(j) for j in session.scalars(query)]


@router.get("/jobs/{job_id}")
def get_job(job_id: str, session: SessionDep, _: Reader) -> JobOut:
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise not_found("job", job_id)
    return JobOut.model_validate(job)


@router.post("/jobs/claim", summary="lease the next runnable job; 204 when none waits",
             response_model=JobOut, responses={204: {"description": "nothing to do"}})
def claim(body: Claim, jobs: JobsDep, _: WorkerRole, broker: BrokerDep
          ) -> JobOut | Response:
    job = jobs.claim(body.worker, [k.value for k in body.kinds] if body.kinds else None)
    if job is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    return _publish(broker, job)


@router.post("/jobs/{job_id}/heartbeat",
             summary="extend the lease, report progress and log; read cancel_requested")
def heartbeat(job_id: str, body: Heartbeat, jobs: JobsDep, _: WorkerRole, broker: BrokerDep
              ) -> JobOut:
    return _publish(broker, jobs.heartbeat(job_id, body.worker, body.attempt, body.progress,
                                           body.log))


@router.post("/jobs/{job_id}/complete", summary="record the result (exactly once)")
def complete(job_id: str, body: Complete, jobs: JobsDep, _: WorkerRole, broker: BrokerDep
             ) -> JobOut:
    return _publish(broker, jobs.complete(job_id, body.worker, body.attempt, body.result))


@router.post("/jobs/{job_id}/fail", summary="give up this attempt; retried with backoff")
def fail(job_id: str, body: Fail, jobs: JobsDep, _: WorkerRole, broker: BrokerDep) -> JobOut:
    return _publish(broker, jobs.fail(job_id, body.worker, body.attempt, body.error,
                                      body.retryable))


@router.post("/jobs/{job_id}/cancel")
def cancel(job_id: str, jobs: JobsDep, _: OperatorRole, broker: BrokerDep) -> JobOut:
    return _publish(broker, jobs.cancel(job_id))
