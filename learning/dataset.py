"""Training windows over recorded episodes (contract.episode format).

A sample at step t of an episode: the observations of steps t-To+1 .. t and the actions of
steps t .. t+Tp-1 (obs horizon To, prediction horizon Tp), padded at the episode's ends by
repeating its first observation and last action, as diffusion policy does; so action 0 of a
predicted chunk is the action for the newest observation, which is what `control.policy.runner`
expects of a chunk. The low-dim observation is follower_position and base_pose, and for a
policy of the simulator's state (`PolicyConfig.obs`) every object_* column the episode has
(the same vector as `Observation.low_dim`); a camera policy sees the robot's own state and
its wrist frames, what the real robot has.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from contract.episode import (
    HUMAN_SHARE_COLUMN,
    META_FILE,
    SEGMENT_COLUMN,
    EpisodeError,
    EpisodeMeta,
    Segment,
    Source,
    load_episode,
)
from learning.config import BLEND_RULES
from learning.hand_features import (
    OBJECT_PREFIX,
    HandKinematics,
    hand_columns,
    hand_keys,
    is_hand_key,
)
from learning.normalize import OBS_MIN_RANGE, MinMax, Normalizer

ROBOT_KEYS = ("follower_position", "base_pose")
ACTION_KEY = "action"


@functools.cache
def _kinematics() -> HandKinematics:
    """One per process: the robot's model, for the hand features of every layout."""
    return HandKinematics()


class DatasetError(ValueError):
    """Episodes that cannot be trained on together (or none at all)."""


@dataclass(frozen=True)
class Layout:
    """What the policy's input and output vectors are made of, recorded in the checkpoint."""

    obs_keys: tuple[tuple[str, int], ...]  # (column, size) in vector order
    action_size: int
    fps: int  # steps per second: the chunk's action spacing is 1 / fps

    @property
    def obs_dim(self) -> int:
        return sum(size for _, size in self.obs_keys)

    @classmethod
    def of(cls, meta: EpisodeMeta, obs: str = "state", hands: bool = False) -> Layout:
        """The layout of ``meta``'s episode for a policy observing ``obs`` (learning.config
        OBSERVATIONS): the object columns only for the simulator's state. ``hands``: then
        the hands' poses, derived from the joints (learning.hand_features)."""
        columns = {c.name: c.size for c in meta.schema.fields}
        missing = [k for k in (*ROBOT_KEYS, ACTION_KEY) if k not in columns]
        if missing:
            raise DatasetError(f"episode {meta.episode_id} lacks columns {missing}")
        keys = [(k, columns[k]) for k in ROBOT_KEYS]
        if obs == "state":
            keys += [(c.name, c.size) for c in meta.schema.fields
                     if c.name.startswith(OBJECT_PREFIX)]
        if hands:
            keys += hand_keys([k for k, _ in keys if k.startswith(OBJECT_PREFIX)])
        return cls(tuple(keys), columns[ACTION_KEY], meta.fps)

    def rows(self, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        """The raw observation vectors (n, obs_dim) from recorded ``columns`` (an episode's
        steps, or one observation's values as rows of one): recorded keys as they are,
        hand features derived from the joints."""
        derived = [k for k, _ in self.obs_keys if is_hand_key(k)]
        hands = hand_columns(derived, columns, _kinematics()) if derived else {}
        parts = []
        for name, size in self.obs_keys:
            if name in hands:
                value = hands[name]
            elif name in columns:
                value = np.asarray(columns[name])
                value = value.reshape(len(value), -1)
            else:
                raise DatasetError(f"the observation has no {name!r}, which the policy "
                                   "was trained on")
            if value.shape[1] != size:
                raise DatasetError(f"{name} has {value.shape[1]} values, the policy expects "
                                   f"{size}")
            parts.append(value)
        return np.concatenate(parts, axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {"obs_keys": [list(k) for k in self.obs_keys], "action_size": self.action_size,
                "fps": self.fps}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Layout:
        return cls(tuple((str(n), int(s)) for n, s in d["obs_keys"]), int(d["action_size"]),
                   int(d["fps"]))


@dataclass
class EpisodeArrays:
    episode_id: str
    obs: np.ndarray  # (n, obs_dim) float32, raw
    action: np.ndarray  # (n, action_size) float32, raw
    human: np.ndarray  # (n,) the person's share of the step's action (1: the person's)
    images: dict[str, np.ndarray]  # camera -> (n, 3, h, w) uint8
    blend: np.ndarray | None = None  # (n,) bool: a hand-over's blend step; None: none
    recovery: np.ndarray | None = None  # (n,) bool: a take-over's recovery; None: unknown

    def __len__(self) -> int:
        return len(self.action)


def find_episode_dirs(paths: Iterable[Path]) -> list[Path]:
    """Each path is an episode directory or a directory of them (one level)."""
    found = []
    for path in map(Path, paths):
        if (path / META_FILE).is_file():
            found.append(path)
        elif path.is_dir():
            found += sorted(p for p in path.iterdir() if (p / META_FILE).is_file())
        else:
            raise DatasetError(f"{path} is neither an episode nor a directory of episodes")
    return found


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(n, H, W, 3) uint8 -> (n, 3, h, w) uint8, area-averaged (antialiased) bilinear, in
    C order (the permuted frames come out of `interpolate` channels-last; see the image
    encoder for what that did)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    return np.ascontiguousarray(x.round().clamp(0, 255).to(torch.uint8).numpy())


def load_episodes(paths: Iterable[Path], cameras: Sequence[str] = (),
                  image_size: tuple[int, int] | None = None, obs: str = "state",
                  hands: bool = False) -> tuple[list[EpisodeArrays], Layout]:
    """Every non-discarded episode under ``paths``, on one common layout (``obs``: what the
    policy observes, `Layout.of`), in a fixed order:
    by reset seed, then id. Not by id alone: ids are random, so the same episodes collected
    again (simulated rollouts are deterministic) trained in another order, and a seeded
    training came out different."""
    keyed: list[tuple[tuple[bool, int, str], EpisodeArrays]] = []
    layout = None
    for path in find_episode_dirs(paths):
        try:
            episode = load_episode(path)
        except EpisodeError as e:
            raise DatasetError(f"{path}: {e}") from e
        meta = episode.meta
        if meta.labels.discarded or meta.num_steps == 0:
            continue
        this = Layout.of(meta, obs, hands)
        if layout is None:
            layout = this
        elif this != layout:
            raise DatasetError(f"episode {meta.episode_id} has layout {this}, others {layout}")
        steps = episode.steps
        low_dim = layout.rows(steps).astype(np.float32)
        images = {}
        for cam in cameras:
            if cam not in meta.cameras:
                raise DatasetError(f"episode {meta.episode_id} has no camera {cam!r}: a "
                                   "camera policy trains on episodes recorded with their "
                                   "wrist cameras")
            if image_size is None:
                raise DatasetError("cameras given without an image size")
            images[cam] = resize_frames(np.stack(list(episode.video(cam))), image_size)
        human, blend = _human_share(steps)
        recovery = (steps[SEGMENT_COLUMN].reshape(-1) == Segment.RECOVERY
                    if SEGMENT_COLUMN in steps else None)
        arrays = EpisodeArrays(meta.episode_id, low_dim, steps[ACTION_KEY].astype(np.float32),
                               human, images, blend, recovery)
        keyed.append(((meta.seed is None, meta.seed or 0, meta.episode_id), arrays))
    if layout is None:
        raise DatasetError("no episodes to train on (none found, or all discarded)")
    keyed.sort(key=lambda pair: pair[0])
    return [arrays for _, arrays in keyed], layout


def _human_share(steps: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
    """The person's share of each step's action, and which steps are blends (None when
    the episode has none)."""
    source = steps["source"]
    blend = source == Source.BLEND
    human = (source == Source.HUMAN).astype(np.float32)
    if not blend.any():
        return human, None
    if HUMAN_SHARE_COLUMN in steps:
        share = steps[HUMAN_SHARE_COLUMN].reshape(len(source)).astype(np.float32)
        human[blend] = np.clip(np.nan_to_num(share[blend]), 0.0, 1.0)
    return human, blend


def split_episodes(episodes: Sequence[EpisodeArrays], val_fraction: float, seed: int
                   ) -> tuple[list[EpisodeArrays], list[EpisodeArrays]]:
    """Train / validation by whole episodes (windows of one episode never straddle the
    split). At least one training episode; a validation one only when two or more exist."""
    n = len(episodes)
    n_val = min(n - 1, max(1, round(n * val_fraction))) if val_fraction > 0 and n >= 2 else 0
    order = np.random.default_rng(seed).permutation(n)
    val = set(order[:n_val].tolist())
    return ([e for i, e in enumerate(episodes) if i not in val],
            [e for i, e in enumerate(episodes) if i in val])


def fit_normalizer(episodes: Sequence[EpisodeArrays]) -> Normalizer:
    return Normalizer(MinMax.fit(np.concatenate([e.obs for e in episodes]), OBS_MIN_RANGE,
                                 "pass"),
                      MinMax.fit(np.concatenate([e.action for e in episodes])))


@dataclass
class Batch:
    obs: torch.Tensor  # (B, To, D) normalised
    images: dict[str, torch.Tensor]  # camera -> (B, To, 3, h, w) float in [0, 1]
    action: torch.Tensor  # (B, Tp, A) normalised
    weight: torch.Tensor  # (B,)
    # (B, Tp): 1 where the action counts in the loss, 0 for a dropped blend step; None: all
    action_mask: torch.Tensor | None = None

    def to(self, device: str) -> Batch:
        return Batch(self.obs.to(device), {k: v.to(device) for k, v in self.images.items()},
                     self.action.to(device), self.weight.to(device),
                     None if self.action_mask is None else self.action_mask.to(device))


def history_rows(t: int | np.ndarray, horizon: int, n: int) -> np.ndarray:
    """The rows of the ``horizon`` observations a policy sees at step ``t`` (or at each of
    the steps ``t``) of an ``n``-step episode, the first repeated before the start."""
    return np.clip(np.asarray(t)[..., None] + np.arange(-horizon + 1, 1), 0, n - 1)


class WindowDataset:
    """All windows of some episodes, normalised once up front (the data is small)."""

    def __init__(self, episodes: Sequence[EpisodeArrays], normalizer: Normalizer,
                 obs_horizon: int, pred_horizon: int, intervention_weight: float = 1.0,
                 policy_step_weight: float = 1.0, blend_rule: str = "drop",
                 recovery_weight: float = 1.0) -> None:
        if not episodes:
            raise DatasetError("a window dataset needs at least one episode")
        if intervention_weight < 0 or policy_step_weight < 0:
            raise DatasetError("window weights cannot be negative")
        if blend_rule not in BLEND_RULES:
            raise DatasetError(f"unknown blend rule {blend_rule!r}; choose one of "
                               f"{', '.join(BLEND_RULES)}")
        if not 0.0 <= recovery_weight <= 1.0:
            raise DatasetError(f"the recovery weight must be in [0, 1], got {recovery_weight}")
        self.obs_horizon, self.pred_horizon = obs_horizon, pred_horizon
        self._obs = [normalizer.obs.normalize(e.obs) for e in episodes]
        self._action = [normalizer.action.normalize(e.action) for e in episodes]
        self._images = [e.images for e in episodes]
        self.cameras = tuple(episodes[0].images)
        self.intervention_weight = intervention_weight
        self.policy_step_weight = policy_step_weight
        self.blend_rule, self.recovery_weight = blend_rule, recovery_weight
        # Per step: the person's share of the action, whether it is a regression target at
        # all (0: left out of the loss), and the weight it carries as one.
        self._human: list[np.ndarray] = []
        self._counted: list[np.ndarray] = []
        self._scale: list[np.ndarray] = []
        for e in episodes:
            human = np.asarray(e.human, np.float32).copy()
            counted = np.ones(len(e), np.float32)
            scale = np.ones(len(e), np.float32)
            if e.blend is not None:
                if blend_rule == "human":
                    human[e.blend] = 1.0
                elif blend_rule == "drop":
                    counted[e.blend] = 0.0
            if e.recovery is not None and recovery_weight < 1.0:
                scale[e.recovery] = recovery_weight
                if recovery_weight == 0.0:
                    counted[e.recovery] = 0.0  # correction steps only
            self._human.append(human)
            self._counted.append(counted)
            self._scale.append(scale)
        # Where every action of every window counts fully, the loss needs no mask.
        self.masked = any((c != 1.0).any() or (w != 1.0).any()
                          for c, w in zip(self._counted, self._scale, strict=True))
        # Windows that would weigh nothing are left out rather than sampled for nothing.
        self.index = np.array([(i, t) for i, e in enumerate(episodes) for t in range(len(e))
                               if self._weight(i, t) > 0], dtype=np.int64).reshape(-1, 2)
        if len(self.index) == 0:
            raise DatasetError("no window carries weight (no human step, and policy steps "
                               "weigh 0)")

    def __len__(self) -> int:
        return len(self.index)

    def _weight(self, i: int, t: int) -> float:
        """A window weighs in by the share of its counted actions a person gave, each as
        much as its scale says (a recovery step's, `recovery_weight`)."""
        _, action_rows = self._rows(t, len(self._action[i]))
        counted = self._counted[i][action_rows]
        if not counted.any():
            return 0.0
        scale = self._scale[i][action_rows] * counted
        human = self._human[i][action_rows]
        if (scale == counted).all():  # as before any step was scaled: the same float steps
            share = float((human * counted).sum() / counted.sum())
            return share * self.intervention_weight + (1.0 - share) * self.policy_step_weight
        return float((scale * (human * self.intervention_weight
                               + (1.0 - human) * self.policy_step_weight)).sum()
                     / counted.sum())

    def _rows(self, t: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        obs_rows = history_rows(t, self.obs_horizon, n)
        action_rows = np.clip(np.arange(t, t + self.pred_horizon), 0, n - 1)
        return obs_rows, action_rows

    def batch(self, indices: Sequence[int] | np.ndarray) -> Batch:
        obs, actions, weights, masks = [], [], [], []
        images: dict[str, list[np.ndarray]] = {c: [] for c in self.cameras}
        for k in indices:
            i, t = self.index[k]
            obs_rows, action_rows = self._rows(int(t), len(self._action[i]))
            obs.append(self._obs[i][obs_rows])
            actions.append(self._action[i][action_rows])
            masks.append(self._counted[i][action_rows] * self._scale[i][action_rows])
            for cam in self.cameras:
                images[cam].append(self._images[i][cam][obs_rows])
            weights.append(self._weight(int(i), int(t)))
        return Batch(torch.from_numpy(np.stack(obs)),
                     {c: torch.from_numpy(np.stack(v)).float() / 255.0 for c, v in images.items()},
                     torch.from_numpy(np.stack(actions)),
                     torch.tensor(weights, dtype=torch.float32),
                     torch.from_numpy(np.stack(masks)) if self.masked else None)
