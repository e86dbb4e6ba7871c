"""LeRobot v3.0 datasets from our episodes and back (DESIGN §9).

The layout, column names, dtypes and statistics follow what LeRobot 0.4.4 itself writes
(`reference/lerobot-v3-sample/` beside DESIGN.md)::

    meta/info.json                                  features, fps, paths, totals
    meta/stats.json                                 dataset-wide statistics
    meta/tasks.parquet                              task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode, with its stats
    data/chunk-000/file-000.parquet                 one row per frame, all episodes
    videos/<key>/chunk-000/file-000.mp4             one video per camera, episodes in order

Pure file conversion: nothing here talks to the server.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from av.video.stream import VideoStream

from contract.episode import (
    SEGMENT_COLUMN,
    EpisodeError,
    EpisodeSchema,
    Labels,
    Mode,
    Segment,
    Source,
    load_episode,
)
from contract.recorder import EpisodeRecorder

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
IMAGE_PREFIX = "observation.images."
STATE, ACTION, INTERVENTION = "observation.state", "action", "intervention"
# Which part of a take-over a frame is (contract.episode.Segment: 0 none or not recorded,
# 1 recovery, 2 correction), for learners that treat the two apart (RaC).
SEGMENT = SEGMENT_COLUMN
# Features every LeRobot frame carries; they are bookkeeping, not robot data.
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
NUM_QUANTILE_BINS = 5000  # LeRobot's histogram resolution for quantiles

_STAT_NAMES = ("min", "max", "mean", "std", "count", *(f"q{int(q * 100):02d}" for q in QUANTILES))
_RESERVED_COLUMNS = frozenset({"step", "t", "source", "mode"})


class LeRobotError(Exception):
    """A dataset (or an episode set) that cannot be converted; the message says why."""


# ---------------------------------------------------------------------------------------
# Statistics, computed as LeRobot 0.4.4 does (lerobot.datasets.compute_stats)


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> Any:
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return edges[0]
    if idx >= len(cumsum):
        return edges[-1]
    before = cumsum[idx - 1]
    in_bin = cumsum[idx] - before
    if in_bin == 0:
        return edges[idx]
    return edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx])


def vector_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """Per-column min/max/mean/std/count and histogram quantiles of (n, d) values.

    Dtypes are kept as LeRobot keeps them (so float32 features get float32 means, bool
    features bool min/max); the quantiles interpolate in a 5000-bin histogram spanning
    [min - 1e-10, max + 1e-10], which is why a constant column reports q01 = 4e-16.
    """
    n = len(batch)
    if n < 2:
        raise LeRobotError("statistics need at least 2 frames per episode")
    lo, hi = np.min(batch, axis=0), np.max(batch, axis=0)
    # Squares in float64: LeRobot squares uint8 pixels in uint8, which wraps and makes its
    # image std 0 (see the reference sample); the true spread is what normalisation needs.
    mean = np.mean(batch, axis=0)
    squares = np.mean(batch.astype(np.float64) ** 2 if batch.dtype == np.uint8 else
                      batch ** 2, axis=0)
    stats = {"min": lo, "max": hi, "mean": mean,
             "std": np.sqrt(np.maximum(0, squares - mean ** 2)), "count": np.array([n])}
    histograms = []
    for i in range(batch.shape[1]):
        edges = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, NUM_QUANTILE_BINS + 1)
        # Counting bools as 0/1 is what np.histogram does anyway, minus its warning.
        values = batch[:, i].astype(np.uint8) if batch.dtype == np.bool_ else batch[:, i]
        histograms.append((np.histogram(values, bins=edges)[0], edges))
    for q in QUANTILES:
        stats[f"q{int(q * 100):02d}"] = np.array([_quantile(hist, edges, q * n)
                                                  for hist, edges in histograms])
    return stats


def sample_indices(length: int) -> list[int]:
    """Which frames of an episode enter its image statistics (LeRobot's sampling)."""
    count = max(min(100, length), min(int(length ** 0.75), 10_000))
    return [int(i) for i in np.round(np.linspace(0, length - 1, count)).astype(int)]


def _downsample(image: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 thinned to about 150 px like LeRobot before image statistics."""
    height, width = image.shape[:2]
    if max(height, width) < 300:
        return image
    factor = int(max(height, width) / 150)
    return image[::factor, ::factor]


def image_stats(frames: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Per-channel statistics of sampled uint8 HxWx3 frames, as (3, 1, 1) in [0, 1]."""
    pixels = np.stack(frames).reshape(-1, 3)
    stats = vector_stats(pixels)
    return {k: v if k == "count" else (v / 255.0).reshape(3, 1, 1)
            for k, v in stats.items()} | {"count": np.array([len(frames)])}


def aggregate_stats(per_episode: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset-wide statistics from per-episode ones: pooled mean and variance, overall
    min/max, count-weighted quantiles (LeRobot's aggregate_feature_stats)."""
    counts = np.stack([s["count"] for s in per_episode]).astype(np.float64)
    means = np.stack([s["mean"] for s in per_episode])
    weights = counts.reshape(counts.shape[0], *([1] * (means.ndim - 1)))
    total = counts.sum()
    mean = (means * weights).sum(axis=0) / total
    variance = ((np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)
                * weights).sum(axis=0) / total
    out = {"min": np.min(np.stack([s["min"] for s in per_episode]), axis=0),
           "max": np.max(np.stack([s["max"] for s in per_episode]), axis=0),
           "mean": mean, "std": np.sqrt(variance),
           "count": np.array([int(total)])}
    for name in _STAT_NAMES[5:]:
        out[name] = (np.stack([s[name] for s in per_episode]) * weights).sum(axis=0) / total
    return out


def _stat_type(value: np.ndarray) -> pa.DataType:
    scalar = (pa.bool_() if value.dtype == np.bool_ else
              pa.int64() if np.issubdtype(value.dtype, np.integer) else pa.float64())
    for _ in range(value.ndim):
        scalar = pa.list_(scalar)
    return scalar


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {name: value.tolist() for name, value in ft.items()}
            for key, ft in stats.items()}


# ---------------------------------------------------------------------------------------
# Export


@dataclass(frozen=True)
class JointNames:
    """What each entry of the state (the follower's joints) and of the action vector is
    called: LeRobot's `names` of observation.state and action. The robot's description
    knows them (`control.session.recording.joint_names`); this package does not."""

    state: tuple[str, ...]
    action: tuple[str, ...]


def _open_encoder(file: Path, fps: int, height: int, width: int
                  ) -> tuple[Any, Any, str]:
    """An mp4 stream: AV1 (libsvtav1, GOP 2, crf 30: LeRobot's defaults) when this PyAV has
    it, else H.264. Returns (container, stream, codec name for info.json)."""
    for codec, name, options in (("libsvtav1", "av1", {"g": "2", "crf": "30",
                                                        "preset": "12"}),
                                 ("libx264", "h264", {"g": "2", "crf": "23"})):
        try:
            container = av.open(str(file), "w", format="mp4")
            stream = container.add_stream(codec, rate=fps, options=options)
        except (av.FFmpegError, ValueError):  # the codec is not compiled in
            container.close()
            continue
        assert isinstance(stream, VideoStream)  # a video codec gives a video stream
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.codec_context.time_base = Fraction(1, fps)
        return container, stream, name
    raise LeRobotError("neither libsvtav1 nor libx264 is available to encode videos")


def _video_feature(height: int, width: int, fps: int, codec: str) -> dict[str, Any]:
    return {"dtype": "video", "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.height": height, "video.width": width, "video.codec": codec,
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                     "video.fps": fps, "video.channels": 3, "has_audio": False}}


def _scalar_feature(dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [1], "names": None}


def _hf_metadata(state_size: int, action_size: int) -> bytes:
    """The `huggingface` schema metadata LeRobot's data files carry (datasets features)."""
    def value(dtype: str) -> dict[str, str]:
        return {"dtype": dtype, "_type": "Value"}

    features = {STATE: {"feature": value("float32"), "length": state_size, "_type": "List"},
                ACTION: {"feature": value("float32"), "length": action_size, "_type": "List"},
                INTERVENTION: value("bool"), SEGMENT: value("int64"),
                "timestamp": value("float32"),
                **{k: value("int64") for k in DEFAULT_FEATURES[1:]}}
    return json.dumps({"info": {"features": features}}).encode()


def _tasks_table(tasks: list[str]) -> pa.Table:
    """task_index with the task string as the pandas index, as pandas.to_parquet writes."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index",
                     "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__",
                     "pandas_type": "object", "numpy_type": "str", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.large_string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table([pa.array(range(len(tasks)), pa.int64()),
                     pa.array(tasks, pa.large_string())], schema=schema)


def export_lerobot(episode_dirs: Sequence[Path], out_dir: Path, *, names: JointNames,
                   robot_type: str = "robocopilot", task_text: str | None = None) -> Path:
    """Write our episodes, in the given order, as one LeRobot v3.0 dataset in out_dir
    (which must not exist or be empty). `task_text` replaces every episode's task name
    (LeRobot policies condition on a language instruction). Returns out_dir."""
    out_dir = Path(out_dir)
    if not episode_dirs:
        raise LeRobotError("no episodes to export")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise LeRobotError(f"{out_dir} exists and is not empty")
    try:
        episodes = [load_episode(Path(p)) for p in episode_dirs]
    except EpisodeError as e:
        raise LeRobotError(f"cannot read episode: {e}") from e
    first = episodes[0].meta
    for ep in episodes:
        if ep.meta.fps != first.fps or ep.meta.cameras != first.cameras:
            raise LeRobotError(f"episode {ep.meta.episode_id}: fps or cameras differ from "
                               f"episode {first.episode_id}; one dataset has one of each")
        if {"follower_position", "action"} - ep.steps.keys():
            raise LeRobotError(f"episode {ep.meta.episode_id} has no follower_position or "
                               "action column")
    fps = first.fps
    state_names, action_names = list(names.state), list(names.action)
    state_size = episodes[0].steps["follower_position"].shape[1]
    action_size = episodes[0].steps["action"].shape[1]
    tasks: list[str] = []
    for ep in episodes:
        if (text := task_text or ep.meta.task) not in tasks:
            tasks.append(text)

    features: dict[str, Any] = {
        STATE: {"dtype": "float32", "shape": [state_size],
                "names": state_names if len(state_names) == state_size else None},
        ACTION: {"dtype": "float32", "shape": [action_size],
                 "names": action_names if len(action_names) == action_size else None},
        INTERVENTION: _scalar_feature("bool"),
        SEGMENT: _scalar_feature("int64"),
    }
    video_keys = {cam: f"{IMAGE_PREFIX}{cam}" for cam in first.cameras}
    encoders = {}
    for cam, (height, width) in first.cameras.items():
        file = out_dir / VIDEO_PATH.format(video_key=video_keys[cam], chunk_index=0,
                                           file_index=0)
        file.parent.mkdir(parents=True, exist_ok=True)
        encoders[cam] = _open_encoder(file, fps, height, width)
        features[video_keys[cam]] = _video_feature(height, width, fps, encoders[cam][2])
    features["timestamp"] = _scalar_feature("float32")
    features.update({k: _scalar_feature("int64") for k in DEFAULT_FEATURES[1:]})

    tables, rows, episode_stats = [], [], []
    start = 0
    for index, ep in enumerate(episodes):
        n = ep.meta.num_steps
        frame_index = np.arange(n, dtype=np.int64)
        # LeRobot's timestamps are frame_index / fps (video sync), not our wall-clock `t`.
        timestamp = frame_index / fps
        columns: dict[str, np.ndarray] = {
            STATE: ep.steps["follower_position"].astype(np.float32),
            ACTION: ep.steps["action"].astype(np.float32),
            # The person's own steps: a hand-over's blend (Source.BLEND) mixes their
            # action with another's, so a learner taking `intervention` as labels skips it.
            INTERVENTION: ep.steps["source"] == Source.HUMAN,
            SEGMENT: (ep.steps[SEGMENT_COLUMN].reshape(n).astype(np.int64)
                      if SEGMENT_COLUMN in ep.steps else np.zeros(n, np.int64)),
            "timestamp": timestamp,
            "frame_index": frame_index,
            "episode_index": np.full(n, index, np.int64),
            "index": start + frame_index,
            "task_index": np.full(n, tasks.index(task_text or ep.meta.task), np.int64),
        }
        stats = {key: vector_stats(v if v.ndim == 2 else v[:, None])
                 for key, v in columns.items()}
        row: dict[str, Any] = {
            "episode_index": index, "tasks": [task_text or ep.meta.task], "length": n,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": start, "dataset_to_index": start + n}
        for cam in first.cameras:
            container, stream, _ = encoders[cam]
            sampled = set(sample_indices(n))
            kept = []
            for i, image in enumerate(ep.video(cam)):
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts = start + i
                for packet in stream.encode(frame):
                    container.mux(packet)
                if i in sampled:
                    kept.append(_downsample(image))
            stats[video_keys[cam]] = image_stats(kept)
            key = f"videos/{video_keys[cam]}"
            row |= {f"{key}/chunk_index": 0, f"{key}/file_index": 0,
                    f"{key}/from_timestamp": start / fps, f"{key}/to_timestamp": (start + n) / fps}
        ordered = {key: stats[key] for key in features}
        for key, ft in ordered.items():
            row |= {f"stats/{key}/{name}": ft[name] for name in _STAT_NAMES}
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        rows.append(row)
        episode_stats.append(ordered)
        columns["timestamp"] = timestamp.astype(np.float32)
        tables.append(_data_table(columns, state_size, action_size))
        start += n
    for container, stream, _ in encoders.values():
        for packet in stream.encode():
            container.mux(packet)
        container.close()

    data_file = out_dir / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), data_file)
    (out_dir / EPISODES_PATH).parent.mkdir(parents=True)
    pq.write_table(_episodes_table(rows), out_dir / EPISODES_PATH)
    pq.write_table(_tasks_table(tasks), out_dir / "meta" / "tasks.parquet")
    dataset_stats = {key: aggregate_stats([s[key] for s in episode_stats]) for key in features}
    (out_dir / "meta" / "stats.json").write_text(json.dumps(_jsonable(dataset_stats), indent=4))
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": len(episodes), "total_frames": start, "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if first.cameras else None, "features": features,
    }
    (out_dir / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return out_dir


def _data_table(columns: dict[str, np.ndarray], state_size: int, action_size: int
                ) -> pa.Table:
    arrays = {
        STATE: pa.FixedSizeListArray.from_arrays(pa.array(columns[STATE].reshape(-1)),
                                                 state_size),
        ACTION: pa.FixedSizeListArray.from_arrays(pa.array(columns[ACTION].reshape(-1)),
                                                  action_size),
        **{k: pa.array(columns[k]) for k in (INTERVENTION, SEGMENT, *DEFAULT_FEATURES)},
    }
    table = pa.table(arrays)
    return table.replace_schema_metadata({b"huggingface": _hf_metadata(state_size,
                                                                       action_size)})


def _episodes_table(rows: list[dict[str, Any]]) -> pa.Table:
    arrays = {}
    for key, sample in rows[0].items():
        values = [r[key] for r in rows]
        if isinstance(sample, np.ndarray):
            arrays[key] = pa.array([v.tolist() for v in values], _stat_type(sample))
        elif key == "tasks":
            arrays[key] = pa.array(values, pa.list_(pa.string()))
        else:
            arrays[key] = pa.array(values, pa.float64() if isinstance(sample, float)
                                   else pa.int64())
    return pa.table(arrays)


# ---------------------------------------------------------------------------------------
# Import


def _safe_name(key: str) -> str:
    """A LeRobot feature key as one of our column names (observation.state ->
    observation_state)."""
    name = re.sub(r"[^a-z0-9_]", "_", key.lower()).strip("_")[:60] or "feature"
    if not name[0].isalpha():
        name = f"f_{name}"
    return f"{name}_" if name in _RESERVED_COLUMNS else name


def _read_info(dataset_dir: Path) -> dict[str, Any]:
    if not dataset_dir.is_dir():
        raise LeRobotError(f"{dataset_dir} is not a directory")
    try:
        info = json.loads((dataset_dir / "meta" / "info.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LeRobotError(f"{dataset_dir} is not a LeRobot dataset: cannot read "
                           f"meta/info.json ({e})") from e
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise LeRobotError("meta/info.json has no features")
    if (version := info.get("codebase_version")) != CODEBASE_VERSION:
        raise LeRobotError(f"unsupported LeRobot codebase_version {version!r}; only "
                           f"{CODEBASE_VERSION} datasets can be imported")
    return info


def _read_parquets(files: list[Path], what: str) -> pa.Table:
    if not files:
        raise LeRobotError(f"no {what} parquet files")
    try:
        return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    except (OSError, pa.ArrowException) as e:
        raise LeRobotError(f"cannot read {what} parquet: {e}") from e


def _column(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        width = len(col[0]) if len(col) else 0
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width)
    return col.to_numpy(zero_copy_only=False)


def _field_columns(info: dict[str, Any], data: pa.Table, names: JointNames
                   ) -> dict[str, str]:
    """LeRobot feature key -> our column name, for the per-frame robot data."""
    state_names, action_names = list(names.state), list(names.action)
    ours = {STATE: ("follower_position", state_names), ACTION: ("action", action_names)}
    mapping = {}
    for key, ft in info["features"].items():
        if ft.get("dtype") in ("video", "image", "string") or key in DEFAULT_FEATURES \
                or key in (INTERVENTION, SEGMENT) or key not in data.column_names:
            continue
        column, expected = ours.get(key, (None, None))
        # Our robot's own columns only when the joint layout is ours, name for name.
        mapping[key] = column if column and ft.get("names") == expected else _safe_name(key)
    if len(set(mapping.values())) != len(mapping):
        raise LeRobotError(f"feature names collide as columns: {sorted(mapping)}")
    return mapping


def _episode_frames(container: Any, start: float, end: float, fps: int) -> Iterator[np.ndarray]:
    """Decoded frames with start <= time < end (half a frame of slack for rounding)."""
    stream = container.streams.video[0]
    half = 0.5 / fps
    container.seek(int((start - half) / stream.time_base) if start > half else 0,
                   stream=stream, backward=True)
    for frame in container.decode(stream):
        if frame.time is None or frame.time < start - half:
            continue
        if frame.time >= end - half:
            return
        yield frame.to_ndarray(format="rgb24")


def import_lerobot(dataset_dir: Path, out_root: Path, *, session_id: str, names: JointNames,
                   operator: str = "lerobot-import", task: str | None = None) -> list[Path]:
    """Write every episode of a LeRobot v3.0 dataset as one of ours under out_root, as
    warm-up demonstrations (no round). A step is human-driven where `intervention` is true,
    else the policy's; without an `intervention` column every step is a human
    demonstration. `task` names our task (default: the dataset's task string)."""
    dataset_dir, out_root = Path(dataset_dir), Path(out_root)
    info = _read_info(dataset_dir)
    fps = info.get("fps")
    if not isinstance(fps, int) or fps <= 0:
        raise LeRobotError("meta/info.json: fps must be a positive integer")
    episodes = _read_parquets(sorted((dataset_dir / "meta" / "episodes").glob("*/*.parquet")),
                              "episodes metadata").sort_by("episode_index")
    data = _read_parquets(sorted((dataset_dir / "data").glob("*/*.parquet")), "data"
                          ).sort_by("index")
    mapping = _field_columns(info, data, names)
    columns = {key: _column(data, key) for key in mapping}
    schema = EpisodeSchema.of(**{mapping[k]: (str(v.dtype), v.shape[1:])
                                 for k, v in columns.items()})
    episode_index = _column(data, "episode_index")
    intervention = (_column(data, INTERVENTION).astype(bool).reshape(len(data))
                    if INTERVENTION in data.column_names else None)
    # A take-over's parts, on the person's steps (a blend exported as not theirs has none).
    segment = None
    if SEGMENT in data.column_names and intervention is not None:
        segment = np.where(intervention, _column(data, SEGMENT).reshape(len(data)), 0)
        if not np.isin(segment, [int(s) for s in Segment]).all():
            raise LeRobotError(f"{SEGMENT} has codes other than {[int(s) for s in Segment]}")
        schema = EpisodeSchema(schema.fields + EpisodeSchema.of(
            **{SEGMENT_COLUMN: ("uint8", (1,))}).fields)
    cameras, video_keys = {}, []
    video_path = info.get("video_path") or VIDEO_PATH
    for key, ft in info["features"].items():
        if ft.get("dtype") == "image":
            raise LeRobotError(f"feature {key}: image features (PNG in parquet) are not "
                               "supported, only video")
        if ft.get("dtype") == "video":
            height, width = ft["shape"][:2]
            if height % 2 or width % 2:
                raise LeRobotError(f"{key}: {height}x{width} is odd; our videos need even "
                                   "sizes")
            cameras[_safe_camera(key)] = (height, width)
            video_keys.append(key)
    written = []
    try:
        for ep in episodes.to_pylist():
            rows = np.flatnonzero(episode_index == ep["episode_index"])
            if len(rows) != ep["length"]:
                raise LeRobotError(f"episode {ep['episode_index']}: {len(rows)} frames in "
                                   f"data, metadata says {ep['length']}")
            frames = {}
            for key in video_keys:
                prefix = f"videos/{key}"
                file = dataset_dir / video_path.format(
                    video_key=key, chunk_index=ep[f"{prefix}/chunk_index"],
                    file_index=ep[f"{prefix}/file_index"])
                try:
                    # Reopened per episode: consecutive episodes usually share one file,
                    # but a seek back is cheap and this keeps no file open between them.
                    with av.open(str(file)) as container:
                        frames[_safe_camera(key)] = list(_episode_frames(
                            container, ep[f"{prefix}/from_timestamp"],
                            ep[f"{prefix}/to_timestamp"], fps))
                except (av.FFmpegError, OSError) as e:
                    raise LeRobotError(f"cannot decode {file}: {e}") from e
                if len(frames[_safe_camera(key)]) != len(rows):
                    raise LeRobotError(f"{file}: {len(frames[_safe_camera(key)])} frames "
                                       f"for episode {ep['episode_index']} of {len(rows)}")
            text = ep["tasks"][0] if ep.get("tasks") else ""
            recorder = EpisodeRecorder(
                out_root, schema, task=task or text, session_id=session_id,
                operator=operator, fps=fps, cameras=cameras, realtime=False,
                info={"lerobot": {"dataset": dataset_dir.name,
                                  "episode_index": ep["episode_index"], "task": text,
                                  "robot_type": info.get("robot_type")}})
            recorder.start()
            try:
                for i, row in enumerate(rows):
                    human = intervention is None or bool(intervention[row])
                    step: dict[str, Any] = {
                        "t": i / fps, "source": Source.HUMAN if human else Source.POLICY,
                        "mode": Mode.TELEOP if human else Mode.POLICY}
                    step |= {mapping[k]: v[row] for k, v in columns.items()}
                    if segment is not None:
                        step[SEGMENT_COLUMN] = np.array([segment[row]], np.uint8)
                    recorder.append(step, {cam: f[i] for cam, f in frames.items()})
                written.append(recorder.finish(Labels()))
            except BaseException:
                recorder.discard()
                raise
    except (KeyError, TypeError, ValueError) as e:
        raise LeRobotError(f"malformed dataset: {e!r}") from e
    return written


def _safe_camera(key: str) -> str:
    name = key.removeprefix(IMAGE_PREFIX)
    return re.sub(r"[^A-Za-z0-9_-]", "_", name)[:64]
