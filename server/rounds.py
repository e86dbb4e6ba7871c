"""How a round runs itself (paper, Algorithm 1), pure: what follows a round's events.

A round given a number of episodes and a robot starts them one after another: the first
when the round opens, each next one when the episode before is stored (the robot has
finished and reset by then). When it holds its episodes it closes, and a round that
closes (by itself or by hand) is followed by its training, from the session's plan:
after the warm-up, behaviour cloning from scratch; after a DAgger round, Continual DAgger
(fine-tune the round's policy on everything so far) or Batched (from scratch on it all).
A round without a number of episodes is run by hand, as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any, Literal, cast

from pydantic import BaseModel, ConfigDict, Field, Strict, field_validator

from contract.training_presets import DEFAULT, PRESETS, job_params
from server.models import JobKind, RoundKind, RoundStatus


class TrainingPlan(BaseModel):
    """A session's training after each round (stored with the session)."""

    model_config = ConfigDict(extra="forbid")
    method: Literal["continual", "batched"] = Field(
        default="continual", description="after a DAgger round: fine-tune its policy "
                                         "(continual) or train from scratch (batched)")
    preset: str = Field(default=DEFAULT, json_schema_extra={"enum": cast(Any, sorted(PRESETS))},
                        description="the training settings, by name (GET /training/presets)")
    auto: Annotated[bool, Strict()] = Field(default=True,
                                            description="train when a round closes")

    @field_validator("preset")
    @classmethod
    def _known(cls, value: str) -> str:
        if value not in PRESETS:
            raise ValueError(f"unknown preset {value!r}: choose one of {sorted(PRESETS)}")
        return value


class Step(StrEnum):
    START_EPISODE = "start_episode"
    CLOSE = "close"
    WAIT = "wait"


@dataclass(frozen=True)
class RoundState:
    kind: RoundKind
    status: RoundStatus
    target: int | None  # episodes the round runs by itself; None: run by hand
    kept: int  # its episodes stored and not discarded
    robot_id: str | None  # the robot that runs it


def next_step(r: RoundState) -> Step:
    """After the round opened or one of its episodes was stored."""
    if r.status is not RoundStatus.OPEN or r.target is None:
        return Step.WAIT
    if r.kept >= r.target:
        return Step.CLOSE
    return Step.START_EPISODE if r.robot_id is not None else Step.WAIT


@dataclass(frozen=True)
class JobSpec:
    kind: JobKind
    base_policy_id: str | None
    params: dict[str, Any]


def training_after(kind: RoundKind, policy_id: str | None, plan: TrainingPlan,
                   name: str) -> JobSpec | None:
    """The training that follows a closed round, on every episode of its session."""
    if kind is RoundKind.EVALUATION or not plan.auto:
        return None
    if kind is RoundKind.DAGGER and plan.method == "continual" and policy_id is not None:
        return JobSpec(JobKind.FINETUNE, policy_id,
                       job_params(plan.preset, name=name, finetune=True))
    return JobSpec(JobKind.FROM_SCRATCH, None, job_params(plan.preset, name=name,
                                                          finetune=False))


def job_name(session_name: str, index: int) -> str:
    """A round's training job's name (the autopilot finds its jobs by it)."""
    return f"{session_name}-round-{index}"
