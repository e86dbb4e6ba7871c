from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from sqlalchemy import func, select

from server.api.deps import (
    NAMES_RESOURCES,
    Reader,
    SessionDep,
    WorkerRole,
    WriteSessionDep,
    conflict,
    not_found,
    unknown_reference,
)
from server.api.schemas import EvaluationCreate, EvaluationOut, PolicyCreate, PolicyOut
from server.models import (
    Artifact,
    Episode,
    Evaluation,
    Policy,
    TeachingSession,
    TrainingJob,
)

router = APIRouter(tags=["policies"])


@router.post("/policies", status_code=status.HTTP_201_CREATED,
             summary="register a trained checkpoint (upload the artifact first)",
             responses=NAMES_RESOURCES)
def create_policy(body: PolicyCreate, session: WriteSessionDep, _: WorkerRole,
                  response: Response) -> PolicyOut:
    if body.job_id is not None:
        # A retried registration (its answer lost on the way) is the same policy: one job
        # attempt's checkpoint is registered once.
        existing = session.scalar(select(Policy).where(
            Policy.job_id == body.job_id, Policy.checkpoint_sha256 == body.checkpoint_sha256))
        if existing is not None:
            response.status_code = status.HTTP_200_OK
            return PolicyOut.model_validate(existing)
    if session.get(Artifact, body.checkpoint_sha256) is None:
        raise conflict(f"artifact {body.checkpoint_sha256} has not been uploaded")
    for model, ident, what in ((TeachingSession, body.session_id, "session"),
                               (Policy, body.parent_id, "parent policy"),
                               (TrainingJob, body.job_id, "job")):
        if ident is not None and session.get(model, ident) is None:
            raise unknown_reference(what, ident)
    wanted = set(body.episode_ids)  # no duplicates (PolicyCreate)
    found = session.scalar(select(func.count()).select_from(Episode)
                           .where(Episode.id.in_(wanted))) if wanted else 0
    if found != len(wanted):
        raise conflict(f"{len(wanted) - (found or 0)} of episode_ids do not exist")
    row = Policy(**body.model_dump())
    session.add(row)
    session.commit()
    return PolicyOut.model_validate(row)


@router.get("/policies")
def list_policies(session: SessionDep, _: Reader,
                  session_id: Annotated[str | None, Query(max_length=36)] = None
                  ) -> list[PolicyOut]:
    query = select(Policy).order_by(Policy.created_at)
    if session_id is not None:
        query = query.where(Policy.session_id == session_id)
    return [PolicyOut.model_validate(p) for p in session.scalars(query)]


@router.get("/policies/{policy_id}")
def get_policy(policy_id: str, session: SessionDep, _: Reader) -> PolicyOut:
    row = session.get(Policy, policy_id)
    if row is None:
        raise not_found("policy", policy_id)
    return PolicyOut.model_validate(row)


@router.post("/evaluations", status_code=status.HTTP_201_CREATED, responses=NAMES_RESOURCES)
def create_evaluation(body: EvaluationCreate, session: WriteSessionDep, _: WorkerRole
                      ) -> EvaluationOut:
    if session.get(Policy, body.policy_id) is None:
        raise unknown_reference("policy", body.policy_id)
    if body.job_id is not None and session.get(TrainingJob, body.job_id) is None:
        raise unknown_reference("job", body.job_id)
    row = Evaluation(**body.model_dump())
    session.add(row)
    session.commit()
    return EvaluationOut.model_validate(row)


@router.get("/policies/{policy_id}/evaluations")
def list_evaluations(policy_id: str, session: SessionDep, _: Reader) -> list[EvaluationOut]:
    if session.get(Policy, policy_id) is None:
        raise not_found("policy", policy_id)
    rows = session.scalars(select(Evaluation).where(Evaluation.policy_id == policy_id)
                           .order_by(Evaluation.created_at))
    return [EvaluationOut.model_validate(e) for e in rows]
