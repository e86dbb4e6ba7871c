"""Request and response bodies of the REST API."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from annotated_types import Ge, Le
from pydantic import BaseModel, ConfigDict, Field, model_validator

from server.api.guards import NUL_REFUSED, has_nul
from server.json_types import INTEGER, Boolean, Integer, Number
from server.models import CommandKind, CommandStatus, JobKind, JobStatus, Role, RoundKind
from server.rounds import TrainingPlan
from server.stopping import StoppingRule

Name = Field(min_length=1, max_length=128, pattern=r"^[\w .@:-]+$")
Id = Field(min_length=1, max_length=36)


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _no_nul(cls, data: Any) -> Any:
        # See server.api.guards.RefuseNulInUrls: PostgreSQL cannot store it, SQLite would.
        if has_nul(data):
            raise ValueError(NUL_REFUSED)
        return data


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Health(BaseModel):
    status: str
    database: str
    version: str


class TokenCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"role": "worker", "name": "gpu-box-1"}]})
    role: Role
    name: str = Name
    operator: str | None = Field(default=None, min_length=1, max_length=128,
                                 description="the person the token belongs to")


class TokenOut(Out):
    id: str
    name: str
    role: Role
    created_at: datetime
    revoked_at: datetime | None


class TokenCreated(TokenOut):
    token: str = Field(description="the secret; shown this once, stored only as a hash")


class WhoAmI(BaseModel):
    token_id: str
    role: Role
    name: str


class SessionCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"name": "beam picking, week 3", "task": "pick", "settings": {"fps": 30},
         "stopping_rule": {"max_intervention_upper": 0.2, "intervention_rounds": 2}}]})
    name: str = Name
    task: str = Field(min_length=1, max_length=64, pattern=r"^[a-z][a-z0-9_]*$")
    settings: dict[str, Any] = Field(default_factory=dict)
    stopping_rule: StoppingRule = Field(default_factory=StoppingRule)
    training: TrainingPlan | None = Field(
        default=None, description="the training after each round; none: by hand")


class SessionUpdate(Body):
    name: str | None = Name
    settings: dict[str, Any] | None = None
    stopping_rule: StoppingRule | None = None
    training: TrainingPlan | None = None


class SessionOut(Out):
    id: str
    name: str
    task: str
    settings: dict[str, Any]
    stopping_rule: dict[str, Any]
    training: dict[str, Any] | None
    created_by: str
    created_at: datetime


# "then" of a rule the round's fields must keep: the field present and not null.
def _needs(name: str) -> dict[str, Any]:
    return {"required": [name], "properties": {name: {"type": "string"}}}


_RUNS_ITSELF: dict[str, Any] = {"properties": {"episodes": {"type": "integer"}},
                                "required": ["episodes"]}


class RoundCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"kind": "dagger", "policy_id": "0b6f8f2e-6d0c-4f7e-9a55-3f7c2b8d9e10"}],
        # The rules of _driven below, for clients (and the fuzz run) to read.
        "allOf": [{"if": _RUNS_ITSELF, "then": _needs("robot_id")},
                  {"if": {"properties": {"kind": {"const": RoundKind.DAGGER.value}},
                          "required": ["kind"]},
                   "then": _needs("policy_id")}]})
    kind: RoundKind
    policy_id: str | None = Field(default=None, max_length=36,
                                  description="the policy that drives this round (a DAgger "
                                              "round needs one)")
    episodes: Annotated[int, Ge(1), Le(10_000), INTEGER] | None = Field(
        default=None, description="run this many episodes one after another, then close; "
                                  "none: run by hand")
    robot_id: str | None = Field(default=None, max_length=36,
                                 description="the robot that runs the episodes")

    @model_validator(mode="after")
    def _driven(self) -> RoundCreate:
        # A DAgger round without a policy is a round of demonstrations that its statistics
        # would judge as a policy's (100 % intervened): refused, run by hand or not.
        if self.kind is RoundKind.DAGGER and self.policy_id is None:
            raise ValueError("a DAgger round needs the policy that drives it (policy_id): "
                             "train one on the warm-up first")
        if self.episodes is not None and self.robot_id is None:
            raise ValueError("a round that runs its episodes needs the robot (robot_id)")
        return self


class RoundOut(Out):
    id: str
    session_id: str
    index: int
    kind: RoundKind
    policy_id: str | None
    status: str
    started_at: datetime
    ended_at: datetime | None
    target_episodes: int | None
    robot_id: str | None
    training_job_id: str | None
    awaiting_reset: bool  # the operator is to confirm the scene is reset (POST .../next)
    created_by: str | None


class EpisodeOut(Out):
    id: str
    session_id: str
    round_id: str | None
    policy_id: str | None
    artifact_sha256: str
    content_hash: str
    size_bytes: int
    task: str
    operator: str
    seed: int | None
    num_steps: int
    num_human_steps: int
    interventions: list[list[int]]
    duration_s: float | None
    success: bool | None
    subtasks: dict[str, bool | None]
    discarded: bool
    notes: str
    labelled_by: str | None
    labelled_at: datetime | None
    partial: bool
    recorded_at: datetime
    uploaded_at: datetime


class LabelsUpdate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"success": False, "subtasks": {"open_door": True, "pick_tomato": False},
         "notes": "dropped the tomato"}]})
    success: Boolean | None = None
    subtasks: dict[str, Boolean | None] | None = None
    discarded: Boolean | None = None
    notes: str | None = Field(default=None, max_length=4000)


class PolicyCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"name": "pick-r2", "checkpoint_sha256": "ab" * 32, "episode_ids": [],
         "metrics": {"train_loss": 0.012}}]})
    name: str = Name
    session_id: str | None = Field(default=None, max_length=36)
    checkpoint_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    parent_id: str | None = Field(default=None, max_length=36)
    job_id: str | None = Field(default=None, max_length=36)
    episode_ids: list[str] = Field(default_factory=list, max_length=1_000_000,
                                   json_schema_extra={"uniqueItems": True})
    metrics: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _unique_episodes(self) -> PolicyCreate:
        if len(set(self.episode_ids)) != len(self.episode_ids):
            raise ValueError("episode_ids has duplicates")
        return self


class PolicyOut(Out):
    id: str
    name: str
    session_id: str | None
    checkpoint_sha256: str
    parent_id: str | None
    job_id: str | None
    episode_ids: list[str]
    metrics: dict[str, Any]
    created_at: datetime


class EvaluationCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"policy_id": "0b6f8f2e-6d0c-4f7e-9a55-3f7c2b8d9e10", "split": "test",
         "episodes": 50, "successes": 41}]})
    policy_id: str = Id
    job_id: str | None = Field(default=None, max_length=36)
    split: str = Field(pattern=r"^(train|test)$")
    episodes: Integer = Field(ge=0)
    successes: Integer = Field(ge=0)
    subtask_successes: dict[str, Integer] = Field(default_factory=dict)
    metrics: dict[str, Any] = Field(default_factory=dict)

    # The one rule here that JSON Schema cannot say (the fuzz test knows it too).
    @model_validator(mode="after")
    def _within_episodes(self) -> EvaluationCreate:
        if self.successes > self.episodes or any(
                not 0 <= v <= self.episodes for v in self.subtask_successes.values()):
            raise ValueError("successes must lie within 0..episodes")
        return self


class EvaluationOut(Out):
    id: str
    policy_id: str
    job_id: str | None
    split: str
    episodes: int
    successes: int
    subtask_successes: dict[str, int]
    metrics: dict[str, Any]
    created_at: datetime


class JobCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"kind": "finetune", "session_id": "5d1c7a9e-2f4b-4c8d-8e1a-6b3f9d2c7e40",
         "base_policy_id": "0b6f8f2e-6d0c-4f7e-9a55-3f7c2b8d9e10",
         "params": {"epochs": 50}, "priority": 0}],
        # Only training from scratch starts from no policy.
        "if": {"properties": {"kind": {"not": {"const": JobKind.FROM_SCRATCH.value}}}},
        "then": {"required": ["base_policy_id"],
                 "properties": {"base_policy_id": {"type": "string"}}}})
    kind: JobKind
    session_id: str | None = Field(default=None, max_length=36)
    base_policy_id: str | None = Field(default=None, max_length=36)
    params: dict[str, Any] = Field(default_factory=dict)
    priority: Integer = Field(default=0, ge=-1000, le=1000)
    max_attempts: Integer = Field(default=3, ge=1, le=100)

    @model_validator(mode="after")
    def _base_policy(self) -> JobCreate:
        if self.kind is not JobKind.FROM_SCRATCH and self.base_policy_id is None:
            raise ValueError(f"a {self.kind.value} job needs base_policy_id")
        return self


class FrameOut(BaseModel):
    camera: str
    seq: int
    at: datetime
    size: int


class PresetOut(BaseModel):
    name: str
    description: str
    params: dict[str, Any]
    finetune_steps: int | None


class CurvePoint(Out):
    step: int
    total: int
    loss: float
    val_loss: float | None
    elapsed_s: float


class JobOut(Out):
    id: str
    kind: JobKind
    session_id: str | None
    base_policy_id: str | None
    params: dict[str, Any]
    status: JobStatus
    priority: int
    attempts: int
    max_attempts: int
    run_after: datetime
    worker: str | None
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    progress: float
    log_tail: str
    curve: list[CurvePoint]
    result: dict[str, Any] | None
    error: str | None
    cancel_requested: bool
    created_at: datetime
    finished_at: datetime | None


class Claim(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [{"worker": "gpu-box-1"}]})
    worker: str = Name
    kinds: list[JobKind] | None = None


class ClaimedJob(JobOut):
    lease: str = Field(description="this attempt's lease token: heartbeats, completion and "
                                   "failure carry it; only the claiming credential may")


class LeaseBody(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [{"lease": "token-from-claim"}]})
    lease: str = Field(min_length=1, max_length=128,
                       description="the lease token the claim returned")


class TrainingPoint(Body):
    step: Integer = Field(ge=0)
    total: Integer = Field(ge=1)
    loss: Number = Field(allow_inf_nan=False)
    val_loss: Number | None = Field(default=None, allow_inf_nan=False)
    elapsed_s: Number = Field(ge=0, allow_inf_nan=False,
                              description="seconds since the attempt started training")


class Heartbeat(LeaseBody):
    progress: Number | None = Field(default=None, ge=0, le=1)
    log: str = Field(default="", max_length=64_000, description="new log lines")
    points: list[TrainingPoint] = Field(default_factory=list, max_length=1000,
                                        description="the training curve's new points")


class Complete(LeaseBody):
    result: dict[str, Any] = Field(default_factory=dict)


class Fail(LeaseBody):
    error: str = Field(min_length=1, max_length=8000)
    retryable: Boolean = True


class RobotRegister(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"name": "sim-1", "backend": "sim", "task": "pick"}]})
    name: str = Name
    backend: str = Field(pattern=r"^(sim|hardware)$")
    task: str | None = Field(default=None, min_length=1, max_length=64,
                             pattern=r"^[a-z][a-z0-9_]*$",
                             description="the task this control process runs")


class RobotState(Body):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"mode": "policy", "in_control": "policy", "episode_id": None,
         "loop_hz": 499.7, "alerts": []}]})
    mode: str = Field(pattern=r"^(idle|teleop|policy|safe)$")
    in_control: str = Field(pattern=r"^(none|policy|human)$")
    episode_id: str | None = Field(default=None, max_length=36)
    loop_hz: Number | None = Field(default=None, ge=0)
    alerts: list[str] = Field(default_factory=list, max_length=100)
    viser_url: str | None = Field(default=None, max_length=200, pattern=r"^https?://",
                                  description="the robot's 3D view, for the console's iframe")


class RobotOut(Out):
    id: str
    name: str
    backend: str
    task: str | None
    registered_at: datetime
    last_heartbeat_at: datetime | None
    state: dict[str, Any]


class RobotRegistered(RobotOut):
    view_key: str = Field(description="signs this robot's 3D view logins; for the control "
                                      "process alone")


class ViewTokenOut(BaseModel):
    token: str = Field(description="opens the robot's 3D view with its actions, until "
                                   "expires_at")
    operator: str
    expires_at: datetime


class CommandCreate(Body):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"kind": "load_policy", "payload": {"policy_id":
                                            "0b6f8f2e-6d0c-4f7e-9a55-3f7c2b8d9e10"}}],
        # A replay names its episode (the rule of _replay_names_its_episode below).
        "if": {"properties": {"kind": {"const": CommandKind.REPLAY_EPISODE.value}},
               "required": ["kind"]},
        "then": {"required": ["payload"],
                 "properties": {"payload": _needs("episode_id")}}})
    kind: CommandKind
    payload: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _replay_names_its_episode(self) -> CommandCreate:
        if self.kind is CommandKind.REPLAY_EPISODE and not isinstance(
                self.payload.get("episode_id"), str):
            raise ValueError('a replay_episode command names the episode: '
                             '{"episode_id": "<id>"}')
        return self


class CommandOut(Out):
    id: str
    robot_id: str
    kind: CommandKind
    payload: dict[str, Any]
    status: CommandStatus
    issued_by: str
    created_at: datetime
    delivered_at: datetime | None


class ArtifactOut(Out):
    sha256: str
    size: int
    created_at: datetime


class RateOut(BaseModel):
    successes: int
    n: int
    value: float | None
    low: float
    high: float


class StatsOut(BaseModel):
    episodes: int
    steps: int
    human_steps: int
    interventions: int
    human_step_fraction: float | None
    interventions_per_episode: float | None
    mean_autonomous_steps_between_interventions: float | None
    intervened: RateOut
    success: RateOut
    autonomous_success: RateOut
    subtasks: dict[str, RateOut]


class RoundStats(BaseModel):
    round_id: str
    index: int
    kind: RoundKind
    stats: StatsOut


class RecommendationOut(BaseModel):
    stop: bool
    reason: str
    criterion: str | None


class SessionStats(BaseModel):
    session: StatsOut
    rounds: list[RoundStats]
    recommendation: RecommendationOut
