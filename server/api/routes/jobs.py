"""The training queue over HTTP: operators enqueue and cancel, workers claim and report."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import select

from server.api.deps import (
    NAMES_RESOURCES,
    BrokerDep,
    JobsDep,
    OperatorRole,
    Principal,
    Reader,
    SessionDep,
    SettingsDep,
    WorkerRole,
    WriteSessionDep,
    not_found,
    unknown_reference,
)
from server.api.schemas import (
    Claim,
    ClaimedJob,
    Complete,
    Fail,
    Heartbeat,
    JobCreate,
    JobOut,
    LeaseBody,
    PresetOut,
)
from server.models import JobStatus, Policy, TeachingSession, TrainingJob
from server.queue import Lease

router = APIRouter(tags=["jobs"])


def _publish(broker: BrokerDep, job: TrainingJob) -> JobOut:
    out = JobOut.model_validate(job)
    broker.publish("job", out.model_dump(mode="json"))
    return out


@router.post("/jobs", status_code=status.HTTP_201_CREATED, summary="enqueue a job",
             responses=NAMES_RESOURCES)
def enqueue(body: JobCreate, session: WriteSessionDep, who: OperatorRole, broker: BrokerDep
            ) -> JobOut:
    if body.session_id is not None and session.get(TeachingSession, body.session_id) is None:
        raise unknown_reference("session", body.session_id)
    if body.base_policy_id is not None and session.get(Policy, body.base_policy_id) is None:
        raise unknown_reference("policy", body.base_policy_id)
    job = TrainingJob(kind=body.kind, session_id=body.session_id,
                      base_policy_id=body.base_policy_id, params=body.params,
                      priority=body.priority, max_attempts=body.max_attempts,
                      created_by=who.name)
    session.add(job)
    session.commit()
    return _publish(broker, job)


@router.get("/training/presets", summary="the named training settings a session's plan "
                                         "and a job may use")
def list_presets(_: Reader, settings: SettingsDep) -> list[PresetOut]:
    return [PresetOut(**p.to_dict()) for p in settings.presets.values()]


@router.get("/jobs")
def list_jobs(session: SessionDep, jobs: JobsDep, _: Reader,
              job_status: Annotated[JobStatus | None, Query(alias="status")] = None,
              limit: Annotated[int, Query(ge=1, le=10_000)] = 1000) -> list[JobOut]:
    jobs.sweep()  # a lease that ran out reads as what it is: back in the queue
    query = select(TrainingJob).order_by(TrainingJob.created_at.desc()).limit(limit)
    if job_status is not None:
        query = query.where(TrainingJob.status == job_status)
    return [JobOut.model_validate(j) for j in session.scalars(query)]


@router.get("/jobs/{job_id}")
def get_job(job_id: str, session: SessionDep, jobs: JobsDep, _: Reader) -> JobOut:
    jobs.sweep()
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise not_found("job", job_id)
    return JobOut.model_validate(job)


@router.post("/jobs/claim", summary="lease the next runnable job; 204 when none waits",
             response_model=ClaimedJob, responses={204: {"description": "nothing to do"}})
def claim(body: Claim, jobs: JobsDep, who: WorkerRole, broker: BrokerDep
          ) -> ClaimedJob | Response:
    claimed = jobs.claim(body.worker, who.token_id,
                         [k.value for k in body.kinds] if body.kinds else None)
    if claimed is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    job, token = claimed
    out = _publish(broker, job)  # the lease token goes to the claimant only
    return ClaimedJob(**out.model_dump(), lease=token)


def _lease(body: LeaseBody, who: Principal) -> Lease:
    return Lease(body.lease, who.token_id)


@router.post("/jobs/{job_id}/heartbeat",
             summary="extend the lease, report progress and log; read cancel_requested",
             responses={409: {"description": "not the holder of a live lease"}})
def heartbeat(job_id: str, body: Heartbeat, jobs: JobsDep, who: WorkerRole, broker: BrokerDep
              ) -> JobOut:
    return _publish(broker, jobs.heartbeat(job_id, _lease(body, who), body.progress, body.log,
                                           [p.model_dump() for p in body.points]))


@router.post("/jobs/{job_id}/complete", summary="record the result (exactly once)",
             responses={409: {"description": "not the holder of a live lease"}})
def complete(job_id: str, body: Complete, jobs: JobsDep, who: WorkerRole, broker: BrokerDep
             ) -> JobOut:
    return _publish(broker, jobs.complete(job_id, _lease(body, who), body.result))


@router.post("/jobs/{job_id}/fail", summary="give up this attempt; retried with backoff",
             responses={409: {"description": "not the holder of a live lease"}})
def fail(job_id: str, body: Fail, jobs: JobsDep, who: WorkerRole, broker: BrokerDep) -> JobOut:
    return _publish(broker, jobs.fail(job_id, _lease(body, who), body.error, body.retryable))


@router.post("/jobs/{job_id}/cancel",
             responses={409: {"description": "the job has ended already"}})
def cancel(job_id: str, jobs: JobsDep, _: OperatorRole, broker: BrokerDep) -> JobOut:
    return _publish(broker, jobs.cancel(job_id))
