"""What the control process records: this robot's step schema, and the sink that turns a
control-loop `StepRecord` into a recorder row (DESIGN §9)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from contract.episode import HUMAN_SHARE_COLUMN, SEGMENT_COLUMN, EpisodeSchema, Labels
from contract.lerobot import JointNames
from contract.recorder import EpisodeRecorder
from control.core.policy_rate import StepRecord
from control.robot.description import RobotDescription
from control.tasks.base import ActionLayout


def joint_names(robot: RobotDescription) -> JointNames:
    """What the entries of this robot's state and action vectors are called (LeRobot's
    feature names)."""
    layout = ActionLayout.for_robot(robot)
    return JointNames(tuple(layout.joint_names), tuple(layout.names))


def step_schema(robot: RobotDescription, leader: RobotDescription,
                objects: Mapping[str, np.ndarray]) -> EpisodeSchema:
    """Columns of a recorded step for this robot; ``objects`` is a sample of the task's
    object state (its keys and sizes become `object_<name>` columns)."""
    layout = ActionLayout.for_robot(robot)
    n_follower = len(layout.joint_names)
    n_leader = len(leader.actuated_joint_names)
    fields: dict[str, tuple[str, tuple[int, ...]]] = {
        "follower_position": ("float32", (n_follower,)),
        "follower_velocity": ("float32", (n_follower,)),
        "follower_torque": ("float32", (n_follower,)),
        "leader_position": ("float32", (n_leader,)),
        "leader_velocity": ("float32", (n_leader,)),
        "leader_torque": ("float32", (n_leader,)),
        "base_pose": ("float32", (3,)),
        "base_velocity": ("float32", (3,)),
        "action": ("float32", (layout.size,)),
        "proposal": ("float32", (layout.size,)),
        "policy_doubt": ("float32", (1,)),  # NaN: the policy gave none
        # control.policy.chunking.ChunkSwitch: a new chunk took over here (late or not)
        "chunk_switch": ("uint8", (1,)),
        "chunk_standing": ("bool", (1,)),  # the robot held still instead of a chunk's action
        # the person's share of the action: between 0 and 1 in a hand-over's blend
        HUMAN_SHARE_COLUMN: ("float32", (1,)),
        SEGMENT_COLUMN: ("uint8", (1,)),  # contract.episode.Segment: recovery, correction
    }
    for name, value in objects.items():
        fields[f"object_{name}"] = ("float32", (int(np.asarray(value).size),))
    return EpisodeSchema.of(**fields)


def step_row(record: StepRecord) -> dict[str, Any]:
    obs, lead, follower = record.observation, record.leader, record.follower
    row: dict[str, Any] = {
        "t": record.t, "source": int(record.source), "mode": int(record.mode),
        "follower_position": follower.position, "follower_velocity": follower.velocity,
        "follower_torque": follower.torque,
        "leader_position": lead.position, "leader_velocity": lead.velocity,
        "leader_torque": lead.torque, "base_pose": obs.base_pose,
        "base_velocity": obs.base_velocity, "action": record.action,
        "proposal": record.proposal, "policy_doubt": np.array([record.doubt]),
        "chunk_switch": np.array([int(record.chunk.switch)], np.uint8),
        "chunk_standing": np.array([record.chunk.standing]),
        HUMAN_SHARE_COLUMN: np.array([record.human_share], np.float32),
        SEGMENT_COLUMN: np.array([int(record.segment)], np.uint8),
    }
    for name, value in obs.objects.items():
        row[f"object_{name}"] = np.asarray(value).ravel()
    return row


class RecorderSink:
    """One episode recorded to disk (`run.EpisodeSink`)."""

    def __init__(self, recorder: EpisodeRecorder) -> None:
        self.recorder = recorder
        self.recorder.start()

    @property
    def episode_id(self) -> str:
        return self.recorder.meta.episode_id

    def append(self, record: StepRecord, frames: dict[str, np.ndarray] | None) -> None:
        self.recorder.append(step_row(record), frames)

    def finish(self, outcome: dict[str, object]) -> str | None:
        if self.recorder.num_steps == 0:
            self.recorder.discard()
            return None
        subtasks = outcome.get("subtasks")
        labels = Labels(success=bool(outcome.get("success")),
                        subtasks=dict(subtasks) if isinstance(subtasks, dict) else {})
        return str(self.recorder.finish(labels))

    def discard(self) -> None:
        self.recorder.discard()


def recorder_factory(root: Path, robot: RobotDescription, leader: RobotDescription,
                     objects: Mapping[str, np.ndarray], *, task: str, session_id: str,
                     operator: str, fps: int, cameras: Mapping[str, tuple[int, int]],
                     realtime: bool, round_id: str | None = None,
                     policy_id: str | None = None) -> Callable[[int, dict[str, object]],
                                                               RecorderSink]:
    """A `run.SinkFactory` writing each episode under ``root``."""
    schema = step_schema(robot, leader, objects)
    root.mkdir(parents=True, exist_ok=True)

    def make(seed: int, info: dict[str, object]) -> RecorderSink:
        # A start command from the server names the session, round and policy it is for.
        def given(key: str, default: str | None) -> str | None:
            value = info.get(key)
            return str(value) if value is not None else default

        return RecorderSink(EpisodeRecorder(
            root, schema, task=task, session_id=given("session_id", session_id) or session_id,
            operator=given("operator", operator) or operator, fps=fps, cameras=cameras,
            round_id=given("round_id", round_id), policy_id=given("policy_id", policy_id),
            seed=seed, info={k: v for k, v in info.items() if _jsonable(v)},
            realtime=realtime))

    return make


def _jsonable(value: object) -> bool:
    return isinstance(value, (str, int, float, bool, list, dict, type(None)))
