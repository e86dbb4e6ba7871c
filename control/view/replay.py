"""A stored episode played back in the 3D view: the follower, the leader and the policy's
proposal at each recorded step, and a clock that steps through them at the recorded rate.

Pure but for the clock's thread: the episode's columns in, poses out (control.view.viser
draws them and owns the scrubber).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from contract.episode import Episode, Source
from control.robot.description import RobotDescription
from control.tasks.base import ActionLayout

# How many recorded proposals ahead the replay draws as the hands' paths: the length of a
# policy's action chunk (the proposal of step k is the action it proposed for step k).
PATH_STEPS = 8
COLUMNS = ("follower_position", "base_pose", "leader_position", "proposal", "source")
_DROVE = {int(Source.NONE): "nobody", int(Source.POLICY): "the policy",
          int(Source.HUMAN): "the human", int(Source.BLEND): "both (a hand-over)"}


class ReplayError(ValueError):
    """An episode this robot's view cannot replay (another robot's, or no joints)."""


@dataclass(frozen=True)
class ReplayFrame:
    follower: np.ndarray  # joint positions (action layout)
    base_pose: np.ndarray
    leader: np.ndarray  # leader joints
    chunk: list[np.ndarray] | None  # the proposal from this step on; None: nothing proposed
    drove: str  # who drove the step, in words


@dataclass(frozen=True)
class EpisodeReplay:
    episode_id: str
    fps: int
    follower: np.ndarray  # (steps, joints)
    base_pose: np.ndarray  # (steps, 3)
    leader: np.ndarray  # (steps, leader joints)
    proposal: np.ndarray  # (steps, action size); NaN rows: no proposal
    source: np.ndarray  # (steps,) contract.episode.Source

    @classmethod
    def from_episode(cls, episode_id: str, episode: Episode, robot: RobotDescription,
                     leader: RobotDescription) -> EpisodeReplay:
        """The replay of a recorded ``episode`` on ``robot`` led by ``leader``; ReplayError
        when the recording is not of such a robot."""
        steps = episode.steps
        missing = [c for c in COLUMNS if c not in steps]
        if missing:
            raise ReplayError(f"episode {episode_id} has no {', '.join(missing)}: it was not "
                              "recorded by a control process")
        layout = ActionLayout.for_robot(robot)
        widths = {"follower_position": len(layout.joint_names), "base_pose": 3,
                  "leader_position": len(leader.actuated_joint_names),
                  "proposal": layout.size}
        for column, width in widths.items():
            got = steps[column].reshape(len(steps[column]), -1).shape[1]
            if got != width:
                raise ReplayError(f"episode {episode_id} was recorded on another robot: its "
                                  f"{column} has {got} values, this robot's {width}")
        if episode.meta.num_steps == 0:
            raise ReplayError(f"episode {episode_id} has no steps to replay")
        follower, base_pose, leader_position, proposal = (
            np.asarray(steps[c], np.float64).reshape(len(steps[c]), -1) for c in widths)
        return cls(episode_id, episode.meta.fps, follower, base_pose, leader_position,
                   proposal, np.asarray(steps["source"]).astype(np.int64))

    @property
    def num_steps(self) -> int:
        return len(self.follower)

    def frame(self, step: int) -> ReplayFrame:
        k = int(np.clip(step, 0, self.num_steps - 1))
        ahead = self.proposal[k:k + PATH_STEPS]
        proposed = np.isfinite(ahead).all(axis=1)
        # Up to the first step with nothing proposed: a path through a gap would be made up.
        usable = int(np.argmin(proposed)) if not proposed.all() else len(ahead)
        chunk = [row for row in ahead[:usable]] if usable else None
        return ReplayFrame(self.follower[k], self.base_pose[k], self.leader[k], chunk,
                           _DROVE.get(int(self.source[k]), "nobody"))

    def describe(self, step: int) -> str:
        """The view's status line at ``step``."""
        k = int(np.clip(step, 0, self.num_steps - 1))
        return (f"**REPLAY** of episode `{self.episode_id[:8]}` · step {k + 1} of "
                f"{self.num_steps} · {k / self.fps:.1f} s · {self.frame(k).drove} drove")


class ReplayClock:
    """Plays steps ``0..num_steps-1`` at ``fps``, from wherever ``seek`` last went, calling
    ``seek(step)`` for each; stops at the last step. Any thread may call its methods."""

    def __init__(self, num_steps: int, fps: float, seek: Callable[[int], None]) -> None:
        self.num_steps, self.fps, self._seek = num_steps, fps, seek
        self.step = 0
        self._playing = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay-clock", daemon=True)
        self._thread.start()

    @property
    def playing(self) -> bool:
        return self._playing.is_set()

    def moved_to(self, step: int) -> None:
        """The scrubber was moved (by a person, or by this clock)."""
        self.step = step

    def play(self) -> None:
        if self.step >= self.num_steps - 1:
            self.step = 0  # played to the end: Play starts it over
            self._seek(0)
        self._playing.set()

    def pause(self) -> None:
        self._playing.clear()

    def close(self) -> None:
        self._closed.set()
        self._playing.set()  # wakes the thread to end
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._closed.is_set():
            self._playing.wait()
            if self._closed.wait(1.0 / self.fps):
                return
            if not self._playing.is_set():
                continue
            step = min(self.step + 1, self.num_steps - 1)
            if step == self.num_steps - 1:
                self._playing.clear()  # before the last step is shown: it shows stopped
            self._seek(step)
