"""The episode on disk: the one definition the recorder writes, the server validates and
learning reads.

An episode is one directory::

    episode.json           EpisodeMeta (schema_version, labels, counts, content hash)
    steps.parquet          one row per recorded step: step, t, source, mode, declared fields
    videos/<camera>.mp4    H.264, one frame per step (frame i = step i)

Array fields are fixed-size-list columns (flattened row-major; the shape lives in the
schema). Everything here is plain file I/O with no robot logic, so any process may import it.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import tarfile
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime
from enum import IntEnum, StrEnum
from pathlib import Path
from typing import IO, Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SCHEMA_VERSION = 1

META_FILE = "episode.json"
STEPS_FILE = "steps.parquet"
VIDEO_DIR = "videos"
# An archive holds the metadata, the steps and one video per camera: more members than this
# is not an episode (20,000 empty video entries took 158 s to refuse, one fsync each).
MAX_ARCHIVE_MEMBERS = 64
# Steps an episode may declare: over an hour at 100 Hz. Checked from the parquet footer
# before a row is decoded (a 0.5 MB parquet of 30 M rows decoded to 1.8 GiB).
MAX_STEPS = 400_000
# Values one array field may hold per step: a robot's joint vectors and object poses are
# tens. Columns are fixed-size lists, so a footer's row count times the schema's widths is
# what decoding costs exactly; both are bounded before a row is read (a 5 kB parquet of one
# field of a million floats per step decodes to 4 GB at a thousand rows).
MAX_FIELD_VALUES = 4096
MAX_STEPS_BYTES = 512 << 20

_NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")
_CAMERA_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
     "float32", "float64"]
)


class EpisodeError(Exception):
    """An episode directory or archive that does not follow this format."""


class MetadataError(EpisodeError):
    """episode.json that does not describe a valid episode."""


class UnpackError(EpisodeError):
    """An archive refused by `unpack`; nothing was written."""


class MemberMissing(UnpackError):
    """The archive is whole but has no such file (an episode without that camera)."""


class Source(IntEnum):
    """Who produced the action of a step (the `source` column)."""

    NONE = 0  # nobody drives: idle, safe stop
    POLICY = 1
    HUMAN = 2
    # A hand-over: the follower's target moves from the source handing over to the one
    # taking over (100 ms), so the action is a mix that nobody gave as such. The person's
    # share of it is the step's `human_share` (HUMAN_SHARE_COLUMN).
    BLEND = 3


# The person's share of each step's action: 1 for HUMAN, 0 for POLICY and NONE, between for
# a BLEND step. Recordings made before blend steps had a label of their own lack it.
HUMAN_SHARE_COLUMN = "human_share"


class Segment(IntEnum):
    """Which part of a take-over a step is (the `takeover_segment` column). A take-over
    often starts by undoing the policy's mistake, back to a state the demonstrations cover
    (recovery), and then carries on with the task (correction); RaC (Hu et al., 2025)
    trains on the two differently. The operator marks the switch, or the end of the first
    retreat marks it."""

    NONE = 0  # not in a take-over: the policy, a demonstration, nobody
    RECOVERY = 1
    CORRECTION = 2


SEGMENT_COLUMN = "takeover_segment"


class Mode(IntEnum):
    """The control mode during a step (the `mode` column)."""

    IDLE = 0
    TELEOP = 1
    POLICY = 2
    SAFE = 3


class Status(StrEnum):
    COMPLETE = "complete"  # finished by the recorder
    PARTIAL = "partial"  # rebuilt after a crash; the last second may be missing


# ---------------------------------------------------------------------------------------
# Step schema


@dataclass(frozen=True)
class Column:
    """One per-step value: a scalar (shape ()) or a fixed-shape array."""

    name: str
    dtype: str
    shape: tuple[int, ...] = ()

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def arrow_type(self) -> pa.DataType:
        scalar = pa.from_numpy_dtype(np.dtype(self.dtype))
        return scalar if self.shape == () else pa.list_(scalar, self.size)


# Present in every episode, in this order, before the declared fields.
BASE_COLUMNS = (
    Column("step", "int64"),
    Column("t", "float64"),  # seconds since the episode started
    Column("source", "uint8"),  # Source
    Column("mode", "uint8"),  # Mode
)
_RESERVED = frozenset(c.name for c in BASE_COLUMNS)


@dataclass(frozen=True)
class EpisodeSchema:
    """The declared per-step fields, e.g. follower_position float32[17]."""

    fields: tuple[Column, ...]

    def __post_init__(self) -> None:
        names = [c.name for c in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in {names}")
        for c in self.fields:
            if not _NAME_RE.fullmatch(c.name) or c.name in _RESERVED:
                raise ValueError(f"bad or reserved field name {c.name!r}")
            if c.dtype not in _DTYPES:
                raise ValueError(f"field {c.name}: unsupported dtype {c.dtype!r}")
            if not all(isinstance(n, int) and n > 0 for n in c.shape):
                raise ValueError(f"field {c.name}: bad shape {c.shape}")
            if c.size > MAX_FIELD_VALUES:
                raise ValueError(f"field {c.name}: {c.size} values per step, more than a "
                                 f"field may hold ({MAX_FIELD_VALUES})")

    @classmethod
    def of(cls, **fields: tuple[str, tuple[int, ...]]) -> EpisodeSchema:
        """`EpisodeSchema.of(follower_position=("float32", (17,)), ...)`"""
        return cls(tuple(Column(name, dtype, tuple(shape)) for name, (dtype, shape) in
                         fields.items()))

    @property
    def columns(self) -> tuple[Column, ...]:
        return BASE_COLUMNS + self.fields

    @property
    def step_bytes(self) -> int:
        """What one decoded step takes in memory."""
        return sum(c.size * np.dtype(c.dtype).itemsize for c in self.columns)

    def arrow_schema(self) -> pa.Schema:
        return pa.schema([pa.field(c.name, c.arrow_type(), nullable=False)
                          for c in self.columns])

    def to_json(self) -> list[dict[str, Any]]:
        return [{"name": c.name, "dtype": c.dtype, "shape": list(c.shape)} for c in self.fields]

    @classmethod
    def from_json(cls, data: Any) -> EpisodeSchema:
        if not isinstance(data, list):
            raise MetadataError("schema must be a list of fields")
        try:
            return cls(tuple(Column(_typed(f, "name", str), _typed(f, "dtype", str),
                                    tuple(_int_list(_typed(f, "shape", list), "shape")))
                             for f in data))
        except (ValueError, TypeError) as e:
            raise MetadataError(f"schema: {e}") from e


def steps_to_table(schema: EpisodeSchema, steps: Mapping[str, np.ndarray]) -> pa.Table:
    """Columns of shape (n, *field.shape) to an arrow table of the episode's schema."""
    arrays = []
    for c in schema.columns:
        values = np.ascontiguousarray(steps[c.name], dtype=c.dtype)
        if values.shape[1:] != c.shape:
            raise ValueError(f"{c.name}: shape {values.shape[1:]}, schema says {c.shape}")
        flat = pa.array(values.reshape(-1), type=pa.from_numpy_dtype(values.dtype))
        arrays.append(flat if c.shape == () else pa.FixedSizeListArray.from_arrays(flat, c.size))
    return pa.Table.from_arrays(arrays, schema=schema.arrow_schema())


def table_to_steps(schema: EpisodeSchema, table: pa.Table) -> dict[str, np.ndarray]:
    steps = {}
    for c in schema.columns:
        col = table.column(c.name).combine_chunks()
        flat = col if c.shape == () else col.flatten()
        steps[c.name] = flat.to_numpy(zero_copy_only=False).reshape((len(col), *c.shape))
    return steps


def intervention_segments(source: Sequence[int] | np.ndarray) -> list[tuple[int, int]]:
    """Take-overs, as [start, end) row ranges.

    A take-over starts where a person took part right after a POLICY step (the hand-over
    blend, or a HUMAN step) and ends after its last HUMAN step, before the blend handing
    back: a person overruled the policy. A run of blend steps alone is no take-over (taken
    and let go within the blend). A demonstration (the person from the first step)
    overrules nothing, and neither does a human run after NONE (e.g. after a safe stop).
    """
    src = np.asarray(source)
    taking_part = np.concatenate([[False], (src == Source.HUMAN) | (src == Source.BLEND),
                                  [False]])
    edges = np.flatnonzero(np.diff(taking_part.astype(np.int8)))
    segments = []
    for start, end in zip(edges[::2], edges[1::2], strict=True):
        human = np.flatnonzero(src[start:end] == Source.HUMAN)
        if start > 0 and src[start - 1] == Source.POLICY and len(human):
            segments.append((int(start), int(start + human[-1] + 1)))
    return segments


def _segments_before_demonstrations_stopped_counting(source: np.ndarray
                                                     ) -> list[tuple[int, int]]:
    """What recordings made before 2026-12-20 declare: a human run from the first step
    counted as a take-over too. Such recordings (waiting in an outbox) stay valid."""
    segments = intervention_segments(source)
    if len(source) and source[0] == Source.HUMAN:
        human = np.flatnonzero(source != Source.HUMAN)
        segments.insert(0, (0, int(human[0]) if len(human) else len(source)))
    return segments


# ---------------------------------------------------------------------------------------
# Metadata


@dataclass
class Labels:
    """Outcome labels: set when the episode ends and possibly revised on the server."""

    success: bool | None = None
    subtasks: dict[str, bool | None] = field(default_factory=dict)  # in task order
    discarded: bool = False
    notes: str = ""


@dataclass
class EpisodeMeta:
    episode_id: str  # uuid4 string
    task: str
    session_id: str
    round_id: str | None  # None for warm-up demonstrations outside any DAgger round
    operator: str
    fps: int
    schema: EpisodeSchema
    cameras: dict[str, tuple[int, int]]  # name -> (height, width)
    created_at: datetime  # timezone-aware
    policy_id: str | None = None
    seed: int | None = None
    finished_at: datetime | None = None
    status: Status = Status.PARTIAL
    labels: Labels = field(default_factory=Labels)
    info: dict[str, Any] = field(default_factory=dict)  # free JSON
    num_steps: int = 0
    num_human_steps: int = 0
    interventions: list[tuple[int, int]] = field(default_factory=list)
    # Steps whose frame repeats the previous one (writer queue overflow or no frame given).
    dropped_frames: dict[str, int] = field(default_factory=dict)
    total_bytes: int = 0  # steps.parquet + videos
    content_hash: str | None = None  # see content_hash()
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> dict[str, Any]:
        return {
            "schema_version": self.schema_version,
            "episode_id": self.episode_id,
            "task": self.task,
            "session_id": self.session_id,
            "round_id": self.round_id,
            "policy_id": self.policy_id,
            "operator": self.operator,
            "seed": self.seed,
            "fps": self.fps,
            "schema": self.schema.to_json(),
            "cameras": {k: list(v) for k, v in self.cameras.items()},
            "created_at": self.created_at.isoformat(),
            "finished_at": None if self.finished_at is None else self.finished_at.isoformat(),
            "status": self.status.value,
            "labels": {"success": self.labels.success, "subtasks": dict(self.labels.subtasks),
                       "discarded": self.labels.discarded, "notes": self.labels.notes},
            "info": self.info,
            "num_steps": self.num_steps,
            "num_human_steps": self.num_human_steps,
            "interventions": [list(s) for s in self.interventions],
            "dropped_frames": dict(self.dropped_frames),
            "total_bytes": self.total_bytes,
            "content_hash": self.content_hash,
        }

    @classmethod
    def from_json(cls, d: Any) -> EpisodeMeta:
        """Strict parse: raises MetadataError naming the first bad key."""
        if not isinstance(d, dict):
            raise MetadataError("metadata must be a JSON object")
        version = _typed(d, "schema_version", int)
        if version != SCHEMA_VERSION:
            raise MetadataError(f"unsupported schema_version {version} (know {SCHEMA_VERSION})")
        if unknown := set(d) - {f.name for f in fields(cls)}:  # to_json writes every field
            raise MetadataError(f"unknown keys {sorted(unknown)}")
        labels = _typed(d, "labels", dict)
        cameras = _typed(d, "cameras", dict)
        meta = cls(
            episode_id=_typed(d, "episode_id", str),
            task=_typed(d, "task", str),
            session_id=_typed(d, "session_id", str),
            round_id=_typed(d, "round_id", str, optional=True),
            policy_id=_typed(d, "policy_id", str, optional=True),
            operator=_typed(d, "operator", str),
            seed=_typed(d, "seed", int, optional=True),
            fps=_typed(d, "fps", int),
            schema=EpisodeSchema.from_json(d.get("schema")),
            cameras={k: _frame_size(v, k) for k, v in cameras.items()},
            created_at=_datetime(_typed(d, "created_at", str)),
            finished_at=_optional_datetime(_typed(d, "finished_at", str, optional=True)),
            status=_status(_typed(d, "status", str)),
            labels=Labels(
                success=_typed(labels, "success", bool, optional=True),
                subtasks={k: _optional_bool(v, k)
                          for k, v in _typed(labels, "subtasks", dict).items()},
                discarded=_typed(labels, "discarded", bool),
                notes=_typed(labels, "notes", str),
            ),
            info=_typed(d, "info", dict),
            num_steps=_typed(d, "num_steps", int),
            num_human_steps=_typed(d, "num_human_steps", int),
            interventions=[_segment(s) for s in _typed(d, "interventions", list)],
            dropped_frames={k: _count(v, k) for k, v in _typed(d, "dropped_frames", dict).items()},
            total_bytes=_typed(d, "total_bytes", int),
            content_hash=_typed(d, "content_hash", str, optional=True),
        )
        if meta.fps <= 0 or meta.num_steps < 0 or meta.total_bytes < 0:
            raise MetadataError("fps must be positive, counts non-negative")
        if not all(_CAMERA_RE.fullmatch(name) for name in meta.cameras):
            raise MetadataError(f"bad camera names {sorted(meta.cameras)}")
        return meta


def _typed(d: Any, key: str, kind: type, optional: bool = False) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise MetadataError(f"missing key {key!r}")
    value = d[key]
    if value is None and optional:
        return None
    # bool is an int in Python; JSON true must not pass for a count.
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise MetadataError(f"{key!r} must be {kind.__name__}, got {type(value).__name__}")
    return value


def _int_list(value: list[Any], what: str) -> list[int]:
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise MetadataError(f"{what} must be a list of integers")
    return value


def _frame_size(value: Any, camera: str) -> tuple[int, int]:
    if not isinstance(value, list) or len(value) != 2:
        raise MetadataError(f"camera {camera!r}: size must be [height, width]")
    h, w = _int_list(value, f"camera {camera!r} size")
    if h <= 0 or w <= 0 or h % 2 or w % 2:
        raise MetadataError(f"camera {camera!r}: size must be positive and even (yuv420p)")
    return h, w


def _segment(value: Any) -> tuple[int, int]:
    if not isinstance(value, list) or len(value) != 2:
        raise MetadataError("interventions must be [start, end] pairs")
    start, end = _int_list(value, "intervention")
    return start, end


def _optional_bool(value: Any, key: str) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise MetadataError(f"subtask {key!r} outcome must be true, false or null")
    return value


def _count(value: Any, key: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise MetadataError(f"dropped_frames[{key!r}] must be a non-negative integer")
    return value


def _optional_datetime(value: str | None) -> datetime | None:
    return None if value is None else _datetime(value)


def _datetime(value: str) -> datetime:
    try:
        parsed = datetime.fromisoformat(value)
    except ValueError as e:
        raise MetadataError(f"bad timestamp {value!r}") from e
    if parsed.tzinfo is None:
        raise MetadataError(f"timestamp {value!r} has no timezone")
    return parsed


def _status(value: str) -> Status:
    try:
        return Status(value)
    except ValueError as e:
        raise MetadataError(f"bad status {value!r}") from e


def read_meta(path: Path) -> EpisodeMeta:
    try:
        data = json.loads((Path(path) / META_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MetadataError(f"cannot read {META_FILE}: {e}") from e
    return EpisodeMeta.from_json(data)


def write_meta(path: Path, meta: EpisodeMeta) -> None:
    """Write episode.json atomically (temp file, fsync, rename)."""
    text = json.dumps(meta.to_json(), indent=2, ensure_ascii=False, allow_nan=False)
    atomic_write(Path(path) / META_FILE, text.encode("utf-8"))


def atomic_write(target: Path, data: bytes) -> None:
    tmp = target.with_name(f".{target.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, target)
    fsync_path(target.parent)


def fsync_path(path: Path) -> None:
    """Flush a file, or a directory's entries (a rename, a new file), to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------
# Layout and content hash


def data_files(meta: EpisodeMeta) -> list[str]:
    """The data files of an episode, relative, in canonical (sorted) order."""
    return sorted([STEPS_FILE, *(f"{VIDEO_DIR}/{cam}.mp4" for cam in meta.cameras)])


def _is_layout_path(rel: str) -> bool:
    if rel in (META_FILE, STEPS_FILE):
        return True
    parts = rel.split("/")
    return (len(parts) == 2 and parts[0] == VIDEO_DIR and parts[1].endswith(".mp4")
            and _CAMERA_RE.fullmatch(parts[1][:-4]) is not None)


def content_hash(path: Path, meta: EpisodeMeta | None = None) -> str:
    """sha256 over (relative path, length, bytes) of episode.json and the data files.

    episode.json enters as the canonical JSON of its metadata without content_hash, so the
    hash covers labels and counts but not itself, and not the file's formatting. `meta`
    stands in for episode.json when given (while sealing).
    """
    path = Path(path)
    meta = read_meta(path) if meta is None else meta
    fields_json = meta.to_json()
    del fields_json["content_hash"]
    canonical = json.dumps(fields_json, sort_keys=True, separators=(",", ":"),
                           ensure_ascii=False).encode("utf-8")
    digest = hashlib.sha256()
    for rel in sorted([META_FILE, *data_files(meta)]):
        size = len(canonical) if rel == META_FILE else (path / rel).stat().st_size
        # The length prefix keeps file boundaries unambiguous.
        digest.update(rel.encode() + b"\0" + size.to_bytes(8, "big"))
        if rel == META_FILE:
            digest.update(canonical)
            continue
        with open(path / rel, "rb") as f:
            while chunk := f.read(1 << 20):
                digest.update(chunk)
    return digest.hexdigest()


def verify(path: Path) -> bool:
    """True when the recorded content hash matches the files."""
    try:
        recorded = read_meta(path).content_hash
        return recorded is not None and recorded == content_hash(path)
    except (OSError, EpisodeError):
        return False


def seal(path: Path, meta: EpisodeMeta) -> EpisodeMeta:
    """Fill total_bytes and content_hash from the files, then write episode.json."""
    path = Path(path)
    meta.total_bytes = sum((path / rel).stat().st_size for rel in data_files(meta))
    meta.content_hash = content_hash(path, meta)
    write_meta(path, meta)
    return meta


# ---------------------------------------------------------------------------------------
# Reading


class VideoFrames:
    """Lazy uint8 HxWx3 frames of one camera; decodes only what is asked for."""

    def __init__(self, file: Path, fps: int, num_frames: int) -> None:
        self.file, self.fps, self.num_frames = file, fps, num_frames

    def __len__(self) -> int:
        return self.num_frames

    def __iter__(self) -> Iterator[np.ndarray]:
        with av.open(str(self.file)) as container:
            for frame in container.decode(video=0):
                yield frame.to_ndarray(format="rgb24")

    def __getitem__(self, index: int) -> np.ndarray:
        if not -self.num_frames <= index < self.num_frames:
            raise IndexError(index)
        index %= self.num_frames
        with av.open(str(self.file)) as container:
            stream = container.streams.video[0]
            assert stream.time_base is not None
            # Seek lands on the keyframe at or before the target; decode forward from there.
            container.seek(int(index / self.fps / stream.time_base), stream=stream)
            for frame in container.decode(stream):
                assert frame.pts is not None
                if round(frame.pts * stream.time_base * self.fps) >= index:
                    return frame.to_ndarray(format="rgb24")
        raise EpisodeError(f"{self.file}: frame {index} not found")


@dataclass
class Episode:
    path: Path
    meta: EpisodeMeta
    steps: dict[str, np.ndarray]  # column -> (num_steps, *shape)

    def video(self, camera: str) -> VideoFrames:
        if camera not in self.meta.cameras:
            raise KeyError(camera)
        return VideoFrames(self.path / VIDEO_DIR / f"{camera}.mp4", self.meta.fps,
                           self.meta.num_steps)


def load_episode(path: Path) -> Episode:
    """Metadata and all step columns; video frames are decoded on access."""
    path = Path(path)
    meta = read_meta(path)
    try:
        table = pq.read_table(path / STEPS_FILE)
    except (OSError, pa.ArrowException) as e:
        raise EpisodeError(f"cannot read {STEPS_FILE}: {e}") from e
    if not table.schema.equals(meta.schema.arrow_schema()):
        raise EpisodeError(f"{STEPS_FILE} columns do not match the declared schema")
    return Episode(path, meta, table_to_steps(meta.schema, table))


def count_video_frames(file: Path) -> int:
    """Frames in a video, counted from its packets (no decoding)."""
    with av.open(str(file)) as container:
        return sum(1 for packet in container.demux(video=0) if packet.size)


def validate_episode(path: Path) -> list[str]:
    """Human-readable problems with an episode directory; empty when it is valid."""
    path = Path(path)
    if not path.is_dir():
        return [f"{path} is not a directory"]
    try:
        meta = read_meta(path)
    except MetadataError as e:
        return [f"bad metadata: {e}"]
    problems = []
    for file in sorted(p for p in path.rglob("*") if not p.is_dir()):
        rel = file.relative_to(path).as_posix()
        if not _is_layout_path(rel) or (rel.startswith(VIDEO_DIR) and
                                        file.stem not in meta.cameras):
            problems.append(f"unexpected file {rel}")
    missing = [rel for rel in data_files(meta) if not (path / rel).is_file()]
    problems += [f"missing {rel}" for rel in missing]
    if STEPS_FILE not in missing:
        problems += _validate_steps(path / STEPS_FILE, meta)
    for camera, (height, width) in meta.cameras.items():
        if f"{VIDEO_DIR}/{camera}.mp4" not in missing:
            problems += _validate_video(path / VIDEO_DIR / f"{camera}.mp4", camera, height,
                                        width, meta.num_steps)
    if not missing:
        if meta.total_bytes != sum((path / rel).stat().st_size for rel in data_files(meta)):
            problems.append("total_bytes does not match the files")
        if meta.content_hash is None:
            problems.append("no content hash")
        elif meta.content_hash != content_hash(path):
            problems.append("content hash mismatch: files or metadata changed")
    return problems


def _validate_steps(file: Path, meta: EpisodeMeta) -> list[str]:
    if meta.num_steps > MAX_STEPS:
        return [f"{meta.num_steps} steps declared, more than an episode may hold "
                f"({MAX_STEPS})"]
    expected = meta.schema.arrow_schema()
    # The footer first: rows and schema are checked before a row is decoded.
    try:
        footer = pq.ParquetFile(file)
        rows, schema = footer.metadata.num_rows, footer.schema_arrow
    except (OSError, pa.ArrowException) as e:
        return [f"{STEPS_FILE} unreadable: {e}"]
    if not schema.equals(expected):
        return [f"{STEPS_FILE} schema {schema.names} does not match the declared schema"
                f" {expected.names} (or their types)"]
    if rows > MAX_STEPS:
        return [f"{STEPS_FILE} has {rows} rows, more than an episode may hold ({MAX_STEPS})"]
    if rows != meta.num_steps:  # nothing decoded for a file its metadata does not describe
        return [f"{STEPS_FILE} has {rows} rows, metadata says {meta.num_steps}"]
    decoded = rows * meta.schema.step_bytes
    if decoded > MAX_STEPS_BYTES:
        return [f"{STEPS_FILE} would take {decoded / 2**20:.0f} MiB decoded, more than an "
                f"episode may ({MAX_STEPS_BYTES >> 20} MiB)"]
    problems = []
    try:
        table = footer.read()
    except (OSError, pa.ArrowException) as e:
        return [f"{STEPS_FILE} unreadable: {e}"]
    if not np.array_equal(table.column("step").to_numpy(), np.arange(table.num_rows)):
        problems.append("step column is not 0, 1, 2, ...")
    source = table.column("source").to_numpy()
    if not np.isin(source, [int(s) for s in Source]).all():
        problems.append("source column has unknown codes")
    if int((source == Source.HUMAN).sum()) != meta.num_human_steps:
        problems.append("num_human_steps does not match the source column")
    if meta.interventions not in (intervention_segments(source),
                                  _segments_before_demonstrations_stopped_counting(source)):
        problems.append("interventions do not match the source column")
    if HUMAN_SHARE_COLUMN in table.column_names:
        problems += _human_share_problems(source, table.column(HUMAN_SHARE_COLUMN))
    if SEGMENT_COLUMN in table.column_names:
        problems += _segment_problems(source, table.column(SEGMENT_COLUMN))
    return problems


def _scalar_column(column: pa.ChunkedArray, rows: int) -> np.ndarray | None:
    """A per-step column of one value a step as a flat array; None when it holds more."""
    col = column.combine_chunks()
    flat = col.flatten() if pa.types.is_fixed_size_list(col.type) else col
    values = flat.to_numpy(zero_copy_only=False)
    return values if len(values) == rows else None


def _segment_problems(source: np.ndarray, column: pa.ChunkedArray) -> list[str]:
    """Recovery and correction only where a person takes part, and in each take-over that
    has them (data from elsewhere may not) every step is one of them, recovery first."""
    segment = _scalar_column(column, len(source))
    if segment is None:
        return [f"{SEGMENT_COLUMN} holds more than one value a step"]
    if not np.isin(segment, [int(s) for s in Segment]).all():
        return [f"{SEGMENT_COLUMN} has unknown codes"]
    person = (source == Source.HUMAN) | (source == Source.BLEND)
    if (segment[~person] != Segment.NONE).any():
        return [f"{SEGMENT_COLUMN} marks a step nobody took over"]
    for start, end in intervention_segments(source):
        part = segment[start:end]
        if (part == Segment.NONE).all():
            continue
        if (part == Segment.NONE).any() or (np.diff(part.astype(np.int16)) < 0).any():
            return [f"{SEGMENT_COLUMN} of the take-over at step {start} is not recovery "
                    "then correction"]
    return []


def _human_share_problems(source: np.ndarray, column: pa.ChunkedArray) -> list[str]:
    """The person's share must agree with who drove: all of a HUMAN step, none of a POLICY
    or NONE one, a share in [0, 1] of a blend."""
    values = _scalar_column(column, len(source))
    if values is None:
        return [f"{HUMAN_SHARE_COLUMN} holds more than one value a step"]
    share = values.astype(np.float64)
    blend = source == Source.BLEND
    if not (np.isfinite(share[blend]).all() and (share[blend] >= 0).all()
            and (share[blend] <= 1).all()):
        return [f"{HUMAN_SHARE_COLUMN} of a blend step is outside [0, 1]"]
    human = source == Source.HUMAN
    if not ((share[human] == 1).all() and (share[~blend & ~human] == 0).all()):
        return [f"{HUMAN_SHARE_COLUMN} disagrees with the source column (1 for HUMAN, 0 for "
                "POLICY and NONE)"]
    return []


def _validate_video(file: Path, camera: str, height: int, width: int, steps: int) -> list[str]:
    try:
        frames = count_video_frames(file)
        with av.open(str(file)) as container:
            stream = container.streams.video[0]
            size = (stream.codec_context.height, stream.codec_context.width)
    except (av.FFmpegError, IndexError, OSError) as e:
        return [f"video {camera} unreadable: {e}"]
    problems = []
    if frames != steps:
        problems.append(f"video {camera} has {frames} frames for {steps} steps")
    if size != (height, width):
        problems.append(f"video {camera} is {size[0]}x{size[1]}, metadata says "
                        f"{height}x{width}")
    return problems


# ---------------------------------------------------------------------------------------
# Transfer archives


def pack(path: Path) -> bytes:
    """An uncompressed tar of the episode directory, byte-identical for identical content.
    Dotfiles at its top are the outbox's own marks (uploaded, rejected, a writer's lock a
    crash left behind), not part of the episode: left out."""
    path = Path(path)
    rels = sorted(p.relative_to(path).as_posix() for p in path.rglob("*")
                  if not p.is_dir() and not (p.parent == path and p.name.startswith(".")))
    if bad := [rel for rel in rels if not _is_layout_path(rel)]:
        raise EpisodeError(f"not part of the episode layout: {bad}")
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for rel in rels:
            data = (path / rel).read_bytes()
            info = tarfile.TarInfo(rel)
            info.size, info.mode, info.mtime = len(data), 0o644, 0
            tar.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def unpack(data: bytes, dest_dir: Path, max_bytes: int) -> Path:
    """Extract a `pack` archive held in memory; see `unpack_file`."""
    return unpack_file(io.BytesIO(data), dest_dir, max_bytes)


def unpack_file(source: str | os.PathLike[str] | IO[bytes], dest_dir: Path,
                max_bytes: int) -> Path:
    """Extract a `pack` archive from a path or a binary file object to dest_dir (which must
    not exist), atomically, reading the tar as a stream: memory stays bounded whatever the
    archive's size, and the file object need not be seekable.

    Only regular files at layout paths are accepted and at most max_bytes of content. Each
    member is checked before a byte of it is written, into a temp dir beside dest_dir that is
    renamed into place only once the whole archive passed; a refused archive leaves nothing.
    """
    dest_dir = Path(dest_dir)
    if dest_dir.exists():
        raise UnpackError(f"{dest_dir} already exists")
    if isinstance(source, (str, os.PathLike)):
        with open(source, "rb") as f:
            return _unpack_stream(f, dest_dir, max_bytes)
    return _unpack_stream(source, dest_dir, max_bytes)


def _unpack_stream(source: IO[bytes], dest_dir: Path, max_bytes: int) -> Path:
    dest_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=dest_dir.parent))
    try:
        try:
            # "r|": an uncompressed tar read front to back, one member at a time.
            with tarfile.open(fileobj=source, mode="r|") as tar:
                names: set[str] = set()
                total = 0
                for member in tar:
                    if len(names) == MAX_ARCHIVE_MEMBERS:
                        raise UnpackError(f"archive has more than {MAX_ARCHIVE_MEMBERS} "
                                          "members: not an episode")
                    _check_member(member, names)
                    if total + member.size > max_bytes:
                        raise UnpackError(f"archive holds at least {total + member.size} "
                                          f"bytes, more than the limit of {max_bytes}")
                    # Counted on what is written, not only on what the header claims.
                    total += _write_member(tar, member, tmp, max_bytes - total)
        except (tarfile.TarError, EOFError) as e:
            raise UnpackError(f"not an uncompressed tar archive: {e}") from e
        if META_FILE not in names:
            raise UnpackError(f"archive has no {META_FILE}")
        if dest_dir.exists():
            raise UnpackError(f"{dest_dir} already exists")
        os.rename(tmp, dest_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_path(dest_dir.parent)
    return dest_dir


def read_member(source: str | os.PathLike[str], name: str, max_bytes: int) -> bytes:
    """One file of a `pack` archive (``videos/left_wrist.mp4``, say), found by reading the
    tar as a stream, with the checks `unpack_file` makes of every member it passes."""
    if not _is_layout_path(name):
        raise UnpackError(f"{name!r} is not part of the episode layout")
    try:
        with open(source, "rb") as f, tarfile.open(fileobj=f, mode="r|") as tar:
            names: set[str] = set()
            for member in tar:
                if len(names) == MAX_ARCHIVE_MEMBERS:
                    break
                _check_member(member, names)
                if member.name != name:
                    continue
                if member.size > max_bytes:
                    raise UnpackError(f"{name!r} holds {member.size} bytes, more than the "
                                      f"limit of {max_bytes}")
                data = tar.extractfile(member)
                assert data is not None  # regular files only, checked before
                return data.read(member.size)
    except (tarfile.TarError, EOFError) as e:
        raise UnpackError(f"not an uncompressed tar archive: {e}") from e
    raise MemberMissing(f"the archive holds no {name!r}")


def _write_member(tar: tarfile.TarFile, member: tarfile.TarInfo, tmp: Path, budget: int
                  ) -> int:
    """Write one checked member; the bytes written, refused past ``budget``."""
    data = tar.extractfile(member)
    assert data is not None  # regular files only, checked before
    target = tmp / member.name
    target.parent.mkdir(exist_ok=True)
    written = 0
    with open(target, "wb") as out:
        while block := data.read(256 << 10):
            written += len(block)
            if written > budget or written > member.size:
                raise UnpackError(f"{member.name!r} holds more bytes than it declares or "
                                  "the archive may hold")
            out.write(block)
        out.flush()
        os.fsync(out.fileno())
    return written


def _check_member(m: tarfile.TarInfo, names: set[str]) -> None:
    if m.name.startswith("/"):
        raise UnpackError(f"absolute path {m.name!r}")
    if ".." in m.name.split("/"):
        raise UnpackError(f"path traversal {m.name!r}")
    if m.type not in (tarfile.REGTYPE, tarfile.AREGTYPE):
        kind = ("symlink" if m.issym() else "hard link" if m.islnk() else
                "sparse file" if m.type == tarfile.GNUTYPE_SPARSE else "non-regular file")
        raise UnpackError(f"{kind} {m.name!r} refused")
    # A PAX sparse entry is a regular file whose header claims a size it does not hold:
    # extracting it writes that size of zeros (5 kB claimed 1 GiB).
    if m.sparse is not None or any(k.startswith("GNU.sparse") for k in m.pax_headers):
        raise UnpackError(f"sparse file {m.name!r} refused")
    if not _is_layout_path(m.name):
        raise UnpackError(f"{m.name!r} is not part of the episode layout")
    if m.name in names:
        raise UnpackError(f"duplicate member {m.name!r}")
    names.add(m.name)
