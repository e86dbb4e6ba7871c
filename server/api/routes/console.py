"""Read-only views the browser console draws from stored episodes: who drove at each step,
how far the human's action was from the policy's proposal, and joint traces, decimated so a
long episode costs the browser a few kilobytes instead of the whole parquet file."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi import Path as PathParam
from pydantic import BaseModel

from contract.episode import (
    SEGMENT_COLUMN,
    VIDEO_DIR,
    EpisodeError,
    MemberMissing,
    Segment,
    load_episode,
    read_member,
    unpack,
)
from server.api.deps import Reader, SessionDep, SettingsDep, StoreDep, not_found, unprocessable
from server.artifacts import ArtifactStore
from server.frames import CAMERA
from server.models import Episode

# The console's own read model, shaped for its plots; not part of the public API contract.
router = APIRouter(prefix="/console", tags=["console"], include_in_schema=False)

ACTION, PROPOSAL = "action", "proposal"


class SourceRun(BaseModel):
    start: int  # first step
    end: int  # one past the last step
    source: int  # contract.episode.Source


class SegmentRun(BaseModel):
    start: int
    end: int
    segment: int  # contract.episode.Segment: recovery or correction


class EpisodeTrace(BaseModel):
    episode_id: str
    num_steps: int
    fps: int
    steps: list[int]  # the sampled step indices every series below is given at
    t: list[float]
    sources: list[SourceRun]  # every step, run-length encoded: nothing is decimated away
    # The take-overs' recovery and correction, every step (none: not recorded)
    segments: list[SegmentRun]
    disagreement: list[float | None] | None  # |action - proposal|; None without both fields
    traces: dict[str, list[list[float | None]]]  # field -> [sample][joint]
    cameras: list[str]  # each has a video: /console/episodes/{id}/videos/{camera}


def _runs(codes: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, end, code) of each run of equal codes."""
    if len(codes) == 0:
        return []
    edges = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate(([0], edges))
    ends = np.concatenate((edges, [len(codes)]))
    return [(int(s), int(e), int(codes[s])) for s, e in zip(starts, ends, strict=True)]


def _segments(steps: dict[str, np.ndarray]) -> list[SegmentRun]:
    if SEGMENT_COLUMN not in steps:
        return []
    return [SegmentRun(start=s, end=e, segment=code)
            for s, e, code in _runs(steps[SEGMENT_COLUMN].reshape(-1)) if code != Segment.NONE]


def _disagreement(steps: dict[str, np.ndarray], index: np.ndarray) -> list[float | None]:
    diff = steps[ACTION][index].astype(np.float64) - steps[PROPOSAL][index]
    # The proposal is NaN where the policy had nothing to propose: no disagreement to show.
    finite = np.isfinite(diff).all(axis=1)
    norms = np.linalg.norm(np.where(np.isfinite(diff), diff, 0.0), axis=1)
    return [float(v) if ok else None for v, ok in zip(norms, finite, strict=True)]


def _json_rows(values: np.ndarray) -> list[list[float | None]]:
    # JSON has no NaN: a missing value is null, which the plot draws as a gap.
    rows: list[list[float]] = values.tolist()
    return [[v if math.isfinite(v) else None for v in row] for row in rows]


def trace(episode_dir: Path, episode_id: str, max_points: int) -> EpisodeTrace:
    episode = load_episode(episode_dir)
    steps, meta = episode.steps, episode.meta
    n = meta.num_steps
    index = np.unique(np.linspace(0, n - 1, min(n, max_points)).round().astype(np.int64)) \
        if n else np.zeros(0, np.int64)
    fields = {c.name for c in meta.schema.fields}
    traces = {c.name: _json_rows(steps[c.name][index].reshape(len(index), -1).astype(np.float64))
              for c in meta.schema.fields
              if c.name.endswith("position") and c.dtype.startswith("float")}
    return EpisodeTrace(
        episode_id=episode_id, num_steps=n, fps=meta.fps, steps=index.tolist(),
        t=steps["t"][index].astype(float).tolist(),
        sources=[SourceRun(start=s, end=e, source=code) for s, e, code in _runs(steps["source"])],
        segments=_segments(steps),
        disagreement=_disagreement(steps, index) if {ACTION, PROPOSAL} <= fields else None,
        traces=traces, cameras=sorted(meta.cameras))


def _trace_from_archive(store: ArtifactStore, sha256: str, episode_id: str, limit: int,
                        max_points: int) -> EpisodeTrace:
    scratch = Path(tempfile.mkdtemp(dir=store.incoming))
    try:
        episode_dir = unpack(store.path(sha256).read_bytes(), scratch / "episode", limit)
        return trace(episode_dir, episode_id, max_points)
    except EpisodeError as e:
        raise unprocessable(f"stored episode {episode_id} cannot be read: {e}") from e
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


@router.get("/episodes/{episode_id}/trace")
def episode_trace(episode_id: str, session: SessionDep, store: StoreDep,
                        settings: SettingsDep, _: Reader,
                        max_points: Annotated[int, Query(ge=2, le=20_000)] = 600
                        ) -> EpisodeTrace:
    row = session.get(Episode, episode_id)
    if row is None or not store.exists(row.artifact_sha256):
        raise not_found("episode", episode_id)
    return _trace_from_archive(store, row.artifact_sha256, episode_id,
                               settings.max_upload_bytes, max_points)


# A video is a few MB at the recorded sizes; past this, it is a download, not a replay.
MAX_VIDEO_BYTES = 256 << 20


@router.get("/episodes/{episode_id}/videos/{camera}", response_class=Response)
def episode_video(episode_id: str,
                  camera: Annotated[str, PathParam(pattern=CAMERA.pattern)],
                  session: SessionDep, store: StoreDep, _: Reader) -> Response:
    """A camera's recorded video (MP4), read out of the stored archive, for the episode
    page's replay. The archive is addressed by its content, so the answer never changes."""
    row = session.get(Episode, episode_id)
    if row is None or not store.exists(row.artifact_sha256):
        raise not_found("episode", episode_id)
    try:
        data = read_member(store.path(row.artifact_sha256), f"{VIDEO_DIR}/{camera}.mp4",
                           MAX_VIDEO_BYTES)
    except MemberMissing as e:
        raise not_found(f"video of camera {camera} in episode", episode_id) from e
    except EpisodeError as e:
        raise unprocessable(f"stored episode {episode_id} cannot be read: {e}") from e
    return Response(data, media_type="video/mp4",
                    headers={"Cache-Control": "private, max-age=86400, immutable"})
