"""How a round runs itself (paper, Algorithm 1), pure: what follows a round's events.

A round given a number of episodes and a robot starts them one after another: the first
when the round opens, each next one when the episode before is stored (the simulation has
reset its scene by then). On a real robot nothing resets the scene but a person: the round
waits until the operator confirms it is reset, then starts the next. When it holds its
episodes it closes, and a round that closes (by itself or by hand) is followed by its
training, from the session's plan: after the warm-up, behaviour cloning from scratch;
after a DAgger round, Continual DAgger (fine-tune the round's policy on everything so far)
or Batched (from scratch on it all).
A round without a number of episodes is run by hand, as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict

from contract.training_presets import DEFAULT, Preset
from server.models import JobKind, RoundKind, RoundStatus


class TrainingPlan(BaseModel):
    """A session's training after each round. The server checks the preset's name against
    its presets (they are the lab's, so not known here) and stores the preset's settings
    with the session: its rounds train as planned even if the lab edits its presets."""

    model_config = ConfigDict(extra="forbid")
    method: Literal["continual", "batched"] = Field(
        default="continual", description="after a DAgger round: fine-tune its policy "
                                         "(continual) or train from scratch (batched)")
    preset: str = Field(default=DEFAULT, max_length=64,
                        description="the training settings, by name (GET /training/presets)")
    obs: Literal["state", "cameras"] = Field(
        default="state", description="what the trained policies observe: the simulator's "
                                     "state (object poses; simulation only), or the wrist "
                                     "cameras and the robot's joints (what a real robot has)")
    auto: Annotated[bool, Strict()] = Field(default=True,
                                            description="train when a round closes")


def plan_record(plan: TrainingPlan, preset: Preset) -> dict[str, Any]:
    """What a session stores: its plan, with its preset's settings as they are now."""
    return {**plan.model_dump(), "settings": preset.to_dict()}


def read_plan(record: dict[str, Any]) -> tuple[TrainingPlan, Preset]:
    """The plan and preset a session stored (``plan_record``)."""
    plan = TrainingPlan.model_validate({k: v for k, v in record.items() if k != "settings"})
    return plan, Preset.from_dict(record["settings"])


class Step(StrEnum):
    START_EPISODE = "start_episode"
    CLOSE = "close"
    WAIT = "wait"
    AWAIT_RESET = "await_reset"  # the operator says when the scene is reset


@dataclass(frozen=True)
class RoundState:
    kind: RoundKind
    status: RoundStatus
    target: int | None  # episodes the round runs by itself; None: run by hand
    kept: int  # its episodes stored and not discarded
    robot_id: str | None  # the robot that runs it
    resets_itself: bool = True  # the robot's scene (a simulation's does; a real one's not)


def next_step(r: RoundState, *, opened: bool = False, reset_confirmed: bool = False) -> Step:
    """After the round ``opened``, one of its episodes was stored, or the operator
    confirmed the scene is reset (``reset_confirmed``)."""
    if r.status is not RoundStatus.OPEN or r.target is None:
        return Step.WAIT
    if r.kept >= r.target:
        return Step.CLOSE
    if r.robot_id is None:
        return Step.WAIT
    # The first episode starts with the round: the operator has just set the scene up.
    if r.resets_itself or opened or reset_confirmed:
        return Step.START_EPISODE
    return Step.AWAIT_RESET


@dataclass(frozen=True)
class JobSpec:
    kind: JobKind
    base_policy_id: str | None
    params: dict[str, Any]


def training_after(kind: RoundKind, policy_id: str | None, plan: TrainingPlan,
                   preset: Preset, name: str) -> JobSpec | None:
    """The training that follows a closed round, on every episode of its session, with
    the settings of the plan's ``preset``."""
    if kind is RoundKind.EVALUATION or not plan.auto:
        return None
    if kind is RoundKind.DAGGER and plan.method == "continual" and policy_id is not None:
        return JobSpec(JobKind.FINETUNE, policy_id, preset.job_params(name=name, finetune=True))
    return JobSpec(JobKind.FROM_SCRATCH, None,
                   {**preset.job_params(name=name, finetune=False), "obs": plan.obs})

