"""The database tables (SQLAlchemy 2 typed mappings). Ids are uuid4 strings so that rows
made by other processes (episodes recorded offline) keep the id they were born with."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
)
from sqlalchemy import Enum as SAEnum
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    return str(uuid.uuid4())


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC on both databases (SQLite would hand back naive values)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Role(StrEnum):
    ADMIN = "admin"
    OPERATOR = "operator"
    CONTROL = "control"
    WORKER = "worker"
    VIEWER = "viewer"


class RoundKind(StrEnum):
    WARMUP = "warmup"
    DAGGER = "dagger"
    EVALUATION = "evaluation"


class RoundStatus(StrEnum):
    OPEN = "open"
    CLOSED = "closed"


class JobKind(StrEnum):
    FROM_SCRATCH = "from_scratch"
    FINETUNE = "finetune"
    EVALUATE = "evaluate"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class CommandKind(StrEnum):
    START_EPISODE = "start_episode"
    STOP_EPISODE = "stop_episode"
    TAKE_OVER = "take_over"
    RELEASE = "release"
    LOAD_POLICY = "load_policy"
    ESTOP = "estop"
    REPLAY_EPISODE = "replay_episode"  # in the 3D view, while idle (payload: episode_id)
    MARK_CORRECTION = "mark_correction"  # in a take-over: recovery over, the person corrects


class CommandStatus(StrEnum):
    PENDING = "pending"
    DELIVERED = "delivered"


def _enum(kind: type[StrEnum]) -> SAEnum:
    # Stored as a checked VARCHAR: a new member needs no ALTER TYPE on PostgreSQL.
    return SAEnum(kind, native_enum=False, create_constraint=True, length=32,
                  values_callable=lambda e: [m.value for m in e], name=kind.__name__.lower())


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UTCDateTime, dict[str, Any]: JSON, list[Any]: JSON}


class Operator(Base):
    __tablename__ = "operators"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ApiToken(Base):
    __tablename__ = "api_tokens"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128))
    role: Mapped[Role] = mapped_column(_enum(Role))
    # sha256 of the secret: a leaked database yields no usable token.
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    operator_id: Mapped[str | None] = mapped_column(ForeignKey("operators.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]
    operator: Mapped[Operator | None] = relationship()


class Robot(Base):
    __tablename__ = "robots"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    backend: Mapped[str] = mapped_column(String(32))
    # The task the control process runs (it registers with it): a session for another task
    # may not start episodes on it.
    task: Mapped[str | None] = mapped_column(String(64))
    # Signs the 3D view's operator logins (contract.view_token); given to the control
    # process when it registers, never shown to readers.
    view_key: Mapped[str | None] = mapped_column(String(64))
    registered_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_heartbeat_at: Mapped[datetime | None]
    state: Mapped[dict[str, Any]] = mapped_column(default=dict)


class RobotCommand(Base):
    __tablename__ = "robot_commands"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    robot_id: Mapped[str] = mapped_column(ForeignKey("robots.id", ondelete="CASCADE"),
                                          index=True)
    kind: Mapped[CommandKind] = mapped_column(_enum(CommandKind))
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[CommandStatus] = mapped_column(_enum(CommandStatus),
                                                  default=CommandStatus.PENDING)
    issued_by: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    delivered_at: Mapped[datetime | None]


class TeachingSession(Base):
    __tablename__ = "teaching_sessions"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128))
    task: Mapped[str] = mapped_column(String(64))
    settings: Mapped[dict[str, Any]] = mapped_column(default=dict)
    stopping_rule: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # What follows each round (server.rounds.TrainingPlan); None: training by hand.
    training: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_by: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Round(Base):
    __tablename__ = "rounds"
    __table_args__ = (UniqueConstraint("session_id", "index", name="session_index"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id"), index=True)
    index: Mapped[int]  # order within the session: 0, 1, 2, ...
    kind: Mapped[RoundKind] = mapped_column(_enum(RoundKind))
    policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    status: Mapped[RoundStatus] = mapped_column(_enum(RoundStatus), default=RoundStatus.OPEN)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None]
    # A round that runs itself (server.rounds): its episodes, the robot that runs them,
    # and the training that followed it.
    target_episodes: Mapped[int | None]
    robot_id: Mapped[str | None] = mapped_column(ForeignKey("robots.id", ondelete="SET NULL"))
    training_job_id: Mapped[str | None] = mapped_column(
        ForeignKey("training_jobs.id", ondelete="SET NULL"))
    # On a real robot, the next episode waits for the operator to say the scene is reset.
    awaiting_reset: Mapped[bool] = mapped_column(default=False, server_default=false())
    # Who started it: the operator of the episodes it starts by itself.
    created_by: Mapped[str | None] = mapped_column(String(128))


class Artifact(Base):
    """A stored blob, addressed by the sha256 of its bytes."""

    __tablename__ = "artifacts"
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Episode(Base):
    __tablename__ = "episodes"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # the recorder's id
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id"), index=True)
    round_id: Mapped[str | None] = mapped_column(ForeignKey("rounds.id"), index=True)
    policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    # Indexed: an upload retried with the same bytes is answered by looking them up.
    artifact_sha256: Mapped[str] = mapped_column(ForeignKey("artifacts.sha256"), index=True)
    content_hash: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int]
    task: Mapped[str] = mapped_column(String(64))
    operator: Mapped[str] = mapped_column(String(128))
    seed: Mapped[int | None]
    num_steps: Mapped[int]
    num_human_steps: Mapped[int]
    interventions: Mapped[list[Any]] = mapped_column(default=list)  # [[start, end), ...]
    duration_s: Mapped[float | None] = mapped_column(Float)
    success: Mapped[bool | None]
    subtasks: Mapped[dict[str, Any]] = mapped_column(default=dict)
    discarded: Mapped[bool] = mapped_column(Boolean, default=False)
    notes: Mapped[str] = mapped_column(Text, default="")
    labelled_by: Mapped[str | None] = mapped_column(String(128))
    labelled_at: Mapped[datetime | None]
    partial: Mapped[bool] = mapped_column(Boolean, default=False)
    recorded_at: Mapped[datetime]
    uploaded_at: Mapped[datetime] = mapped_column(default=utcnow)


class Policy(Base):
    __tablename__ = "policies"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128))
    session_id: Mapped[str | None] = mapped_column(ForeignKey("teaching_sessions.id"),
                                                   index=True)
    checkpoint_sha256: Mapped[str] = mapped_column(ForeignKey("artifacts.sha256"))
    parent_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    job_id: Mapped[str | None] = mapped_column(ForeignKey("training_jobs.id"))
    episode_ids: Mapped[list[Any]] = mapped_column(default=list)  # exactly what it saw
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TrainingJob(Base):
    __tablename__ = "training_jobs"
    __table_args__ = (Index("ix_training_jobs_claim", "status", "priority", "run_after"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    kind: Mapped[JobKind] = mapped_column(_enum(JobKind))
    session_id: Mapped[str | None] = mapped_column(ForeignKey("teaching_sessions.id"))
    # Checked by the API, not a foreign key: policies.job_id already points here, and a
    # cycle of foreign keys would need deferred constraints on both databases.
    base_policy_id: Mapped[str | None] = mapped_column(String(36))
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[JobStatus] = mapped_column(_enum(JobStatus), default=JobStatus.QUEUED)
    priority: Mapped[int] = mapped_column(default=0)
    attempts: Mapped[int] = mapped_column(default=0)
    max_attempts: Mapped[int] = mapped_column(default=3)
    run_after: Mapped[datetime] = mapped_column(default=utcnow)
    worker: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[datetime | None]
    # The running attempt's lease (server.queue): its token's hash, never the token, and the
    # API token id it was issued to.
    lease_token_hash: Mapped[str | None] = mapped_column(String(64))
    lease_holder: Mapped[str | None] = mapped_column(String(36))
    heartbeat_at: Mapped[datetime | None]
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    log_tail: Mapped[str] = mapped_column(Text, default="")
    # The training curve the worker reports (server.queue.extend_curve keeps it bounded).
    curve: Mapped[list[Any]] = mapped_column(default=list)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    created_by: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]


class Evaluation(Base):
    __tablename__ = "evaluations"
    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id"), index=True)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("training_jobs.id"))
    split: Mapped[str] = mapped_column(String(16))
    episodes: Mapped[int]
    successes: Mapped[int]
    subtask_successes: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
