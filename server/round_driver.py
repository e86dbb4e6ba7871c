"""Runs the rounds that run themselves (server.rounds decides, this acts): in the request
whose event moves a round on, in its transaction. A round opened with episodes and a
robot gets its first start command; each episode stored gets the next or closes the
round; a round that closes gets its training job. The server keeps no loop and no state
of its own, so any server process may handle any event (the round's row is locked while
it is moved on, so two episodes stored at once start one episode, not two).

Each function returns the events to publish once the caller has committed.
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from contract.training_presets import round_job_name
from server.models import (
    CommandKind,
    Episode,
    Robot,
    RobotCommand,
    Round,
    RoundStatus,
    TeachingSession,
    TrainingJob,
    utcnow,
)
from server.rounds import RoundState, Step, next_step, read_plan, training_after

Event = tuple[str, Any]  # (kind, row) for the broker, serialised by the caller


def check_task(robot: Robot, teaching: TeachingSession) -> None:
    """An episode for a session of another task would be recorded under the wrong task (a
    kitchen session filling with pick episodes): refused before the robot moves."""
    if robot.task is not None and teaching.task != robot.task:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"session {teaching.name!r} is for task {teaching.task!r}, but "
                            f"robot {robot.name} runs {robot.task!r}: start a session for "
                            f"{robot.task!r}, or run the control process with --task "
                            f"{teaching.task}")


def advance(db: Session, round_id: str, *, opened: bool = False,
            reset_confirmed: bool = False, by: str | None = None) -> list[Event]:
    """Whatever follows the round's last event (it ``opened``, an episode was stored, the
    operator confirmed the scene is reset): start its next episode, wait for the reset,
    or close it. A start is issued by ``by`` (the person who just acted), else by whoever
    started the round: the control process records its episode under that operator."""
    rnd = db.get(Round, round_id, with_for_update=True)
    if rnd is None:
        return []
    kept = _kept(db, rnd.id)
    robot = db.get(Robot, rnd.robot_id) if rnd.robot_id is not None else None
    step = next_step(RoundState(rnd.kind, RoundStatus(rnd.status), rnd.target_episodes,
                                kept, rnd.robot_id, resets_itself=not _real(robot)),
                     opened=opened, reset_confirmed=reset_confirmed)
    waited = rnd.awaiting_reset
    rnd.awaiting_reset = step is Step.AWAIT_RESET
    changed = [("round", rnd)] if waited != rnd.awaiting_reset else []
    if step is Step.START_EPISODE:
        assert rnd.robot_id is not None
        command = RobotCommand(robot_id=rnd.robot_id, kind=CommandKind.START_EPISODE,
                               payload={"session_id": rnd.session_id, "round_id": rnd.id,
                                        "policy_id": rnd.policy_id},
                               issued_by=by or rnd.created_by or f"round {rnd.index}")
        db.add(command)
        return [("command", command), *changed]
    if step is Step.CLOSE:
        return close(db, rnd)
    return changed


def _real(robot: Robot | None) -> bool:
    """A real robot, whose scene a person resets (an emulated one counts: it runs the
    hardware path, confirmation included)."""
    return robot is not None and robot.backend == "hardware"


def close(db: Session, rnd: Round) -> list[Event]:
    """Closes ``rnd`` (if open) and enqueues the training that follows it (once)."""
    closing = rnd.status != RoundStatus.CLOSED
    if closing:
        rnd.status, rnd.ended_at = RoundStatus.CLOSED, utcnow()
        rnd.awaiting_reset = False
    job = _training(db, rnd)
    # The round's event after its job's: it names the job (a round closed earlier by hand,
    # closed again with a plan set since, changes by its job alone).
    return [*([("job", job)] if job else []), *([("round", rnd)] if closing or job else [])]


def _training(db: Session, rnd: Round) -> TrainingJob | None:
    """The training job that follows the closed ``rnd``, enqueued unless it has one, its
    session has no plan, or it holds no episode to learn from."""
    teaching = db.get(TeachingSession, rnd.session_id)
    if (teaching is None or teaching.training is None or rnd.training_job_id is not None
            or not _kept(db, rnd.id)):
        return None
    plan, preset = read_plan(teaching.training)
    spec = training_after(rnd.kind, rnd.policy_id, plan, preset,
                          round_job_name(teaching.name, rnd.index))
    if spec is None:
        return None
    job = TrainingJob(kind=spec.kind, session_id=teaching.id, base_policy_id=spec.base_policy_id,
                      params=spec.params, created_by=f"round {rnd.index}")
    db.add(job)
    db.flush()  # the job's id, for the round
    rnd.training_job_id = job.id
    return job


def _kept(db: Session, round_id: str) -> int:
    """The round's episodes stored and not discarded."""
    return db.scalar(select(func.count()).select_from(Episode).where(
        Episode.round_id == round_id, Episode.discarded.is_not(True))) or 0
