"""Streaming episode writer for the control loop, and crash recovery.

While recording, an episode lives in ``<root>/.partial-<id>/``::

    episode.json              metadata as known at start (status partial, no hash)
    chunks/000000.parquet     one file per second of steps (fps rows), fsync'd, renamed
    videos/<camera>.mp4       fragmented MP4, one fragment per second (keyframe interval)

so a kill -9 loses at most the last second. `finish` merges the chunks into
steps.parquet, seals the metadata and renames the directory to ``<root>/<id>/``;
`recover_partials` does the same for directories a crash left behind. A recorder holds an
exclusive lock on ``.writer.lock`` inside its directory while it writes (the kernel drops it
when the process dies), so recovery skips episodes another live process is still recording:
several control processes, or a pool of rollout workers, may share one root.

`append` only copies the step into a buffer and the frames into bounded queues; parquet
writes and H.264 encoding run on background threads, so a slow disk or encoder shows up as
counted dropped frames, never as a stalled control loop.
"""

from __future__ import annotations

import fcntl
import json
import os
import queue
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from datetime import UTC, datetime
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from contract.episode import (
    STEPS_FILE,
    VIDEO_DIR,
    EpisodeMeta,
    EpisodeSchema,
    Labels,
    MetadataError,
    Source,
    Status,
    fsync_path,
    intervention_segments,
    read_meta,
    seal,
    steps_to_table,
    verify,
    write_meta,
)

PARTIAL_PREFIX = ".partial-"
STAGING_PREFIX = ".starting-"
WRITER_LOCK = ".writer.lock"
STAGING_GRACE_S = 60.0  # a lockless staging dir younger than this may be a start() under way
CHUNK_DIR = "chunks"
_DROPPED_KEY = b"robocopilot.dropped_frames"  # cumulative drops, in each chunk's metadata

# Fragmented MP4 (empty moov, a fragment per keyframe, packets flushed as muxed): every
# completed fragment is readable even if the writer never closes the file.
MUXER_OPTIONS = {"movflags": "frag_keyframe+empty_moov+default_base_moof", "flush_packets": "1"}


def x264_options(fps: int) -> dict[str, str]:
    # zerolatency: no lookahead or B-frames, so each frame leaves the encoder at once and a
    # fragment is complete one second after it started. Fixed GOP = fps: a fragment/second.
    return {"preset": "superfast", "tune": "zerolatency",
            "x264-params": f"keyint={fps}:min-keyint={fps}:scenecut=0"}


class RecorderError(RuntimeError):
    """A background writer failed; the episode cannot be finished as recorded."""


class _VideoEncoder:
    """Writes frame i of the video for step i; steps without a frame repeat the last one."""

    def __init__(self, file: Path, fps: int, height: int, width: int) -> None:
        self.container = av.open(str(file), "w", format="mp4", options=MUXER_OPTIONS)
        self.stream = self.container.add_stream("libx264", rate=fps,
                                                options=x264_options(fps))
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.stream.codec_context.time_base = Fraction(1, fps)
        self.count = 0
        self.last = np.zeros((height, width, 3), np.uint8)

    def write(self, index: int, image: np.ndarray) -> None:
        while self.count < index:
            self._encode(self.last)
        self.last = image
        self._encode(image)

    def close(self, num_frames: int) -> None:
        while self.count < num_frames:
            self._encode(self.last)
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def _encode(self, image: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(image, format="rgb24")
        frame.pts = self.count
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.count += 1


class _Worker(threading.Thread):
    """Calls `handle(*item)` for each queued item until None; keeps the first error."""

    def __init__(self, name: str, items: queue.Queue[Any], handle: Callable[..., None],
                 ) -> None:
        super().__init__(name=name, daemon=True)
        self.items, self.handle = items, handle
        self.error: BaseException | None = None

    def run(self) -> None:
        while (item := self.items.get()) is not None:
            if self.error is None:
                try:
                    self.handle(*item)
                except BaseException as e:  # reported through append/finish
                    self.error = e


class EpisodeRecorder:
    """Records one episode: `start`, `append` per step, then `finish` or `discard`."""

    def __init__(
        self,
        root_dir: Path,
        schema: EpisodeSchema,
        *,
        task: str,
        session_id: str,
        operator: str,
        fps: int,
        cameras: Mapping[str, tuple[int, int]],
        round_id: str | None = None,
        policy_id: str | None = None,
        seed: int | None = None,
        info: Mapping[str, Any] | None = None,
        queue_seconds: float = 2.0,
        realtime: bool = True,
    ) -> None:
        """`realtime`: a full frame queue drops the frame (counted) so the control loop never
        waits; pass False where nothing runs against the clock (simulation faster than real
        time), and `append` waits for the encoder instead."""
        for name, (h, w) in cameras.items():
            if h <= 0 or w <= 0 or h % 2 or w % 2:
                raise ValueError(f"camera {name}: {h}x{w}; yuv420p needs even sizes")
        self.root = Path(root_dir)
        self.meta = EpisodeMeta(
            episode_id=str(uuid.uuid4()), task=task, session_id=session_id,
            round_id=round_id, operator=operator, fps=fps, schema=schema,
            cameras=dict(cameras), created_at=datetime.now(UTC), policy_id=policy_id,
            seed=seed, info=dict(info or {}), dropped_frames=dict.fromkeys(cameras, 0))
        self.path = self.root / f"{PARTIAL_PREFIX}{self.meta.episode_id}"
        self.num_steps = 0
        self._queue_frames = max(1, int(queue_seconds * fps))
        self._realtime = realtime
        self._columns = schema.columns
        self._buffer = self._new_buffer()
        self._workers: dict[str, _Worker] = {}
        self._encoders: dict[str, _VideoEncoder] = {}
        self._frame_queues: dict[str, queue.Queue[Any]] = {}
        self._chunks: queue.Queue[Any] = queue.Queue()  # unbounded: steps are never dropped
        self._chunk_index = 0
        self._state = "new"
        self._lock_fd: int | None = None

    # -- lifecycle ----------------------------------------------------------------------

    def start(self) -> Path:
        if self._state != "new":
            raise RuntimeError(f"recorder already {self._state}")
        # Build the directory under a name recovery ignores, so a .partial-* dir always has
        # its metadata.
        staging = self.root / f"{STAGING_PREFIX}{self.meta.episode_id}"
        staging.mkdir(parents=True)
        self._lock_fd = _lock(staging / WRITER_LOCK, block=True)
        (staging / CHUNK_DIR).mkdir()
        (staging / VIDEO_DIR).mkdir()
        write_meta(staging, self.meta)
        os.rename(staging, self.path)
        fsync_path(self.root)
        for cam, (h, w) in self.meta.cameras.items():
            encoder = _VideoEncoder(self.path / VIDEO_DIR / f"{cam}.mp4", self.meta.fps, h, w)
            frames: queue.Queue[Any] = queue.Queue(self._queue_frames)
            self._encoders[cam], self._frame_queues[cam] = encoder, frames
            self._workers[cam] = _Worker(f"video-{cam}", frames, encoder.write)
        self._workers[CHUNK_DIR] = _Worker("chunks", self._chunks, self._write_chunk)
        for worker in self._workers.values():
            worker.start()
        self._state = "recording"
        return self.path

    def append(self, step_fields: Mapping[str, Any],
               frames: Mapping[str, np.ndarray] | None = None) -> int:
        """Record one step (`t`, `source`, `mode` and every schema field); returns its index.

        Frames are copied, so the caller may reuse its buffers. A camera without a frame, or
        whose queue is full, repeats its previous frame and counts as a dropped frame.
        """
        self._check_recording()
        if len(step_fields) != len(self._columns) - 1:
            expected = {c.name for c in self._columns[1:]}
            raise ValueError(f"step fields {sorted(step_fields)}, expected {sorted(expected)}")
        row = self.num_steps % self.meta.fps
        for column in self._columns[1:]:
            value = np.asarray(step_fields[column.name])
            if value.shape != column.shape:
                raise ValueError(f"{column.name}: shape {value.shape}, expected {column.shape}")
            self._buffer[column.name][row] = value
        self._buffer["step"][row] = self.num_steps
        frames = frames or {}
        if unknown := set(frames) - set(self.meta.cameras):
            raise ValueError(f"unknown cameras {sorted(unknown)}")
        for cam, (h, w) in self.meta.cameras.items():
            image = frames.get(cam)
            if image is None:
                self.meta.dropped_frames[cam] += 1
                continue
            if image.shape != (h, w, 3) or image.dtype != np.uint8:
                raise ValueError(f"camera {cam}: {image.dtype}{image.shape}, expected "
                                 f"uint8({h}, {w}, 3)")
            try:
                self._frame_queues[cam].put((self.num_steps, image.copy()),
                                            block=not self._realtime)
            except queue.Full:
                self.meta.dropped_frames[cam] += 1
        self.num_steps += 1
        if row == self.meta.fps - 1:
            self._flush_buffer(self.meta.fps)
        return self.num_steps - 1

    def finish(self, labels: Labels | None = None, info: Mapping[str, Any] | None = None,
               ) -> Path:
        """Close the episode as complete; returns ``<root>/<id>/``."""
        self._check_recording()
        if self.num_steps == 0:
            raise ValueError("no steps recorded: discard() the episode instead")
        self._flush_buffer(self.num_steps % self.meta.fps)
        self._stop_workers()
        errors = [w.error for w in self._workers.values() if w.error is not None]
        if errors:
            self._state = "failed"
            raise RecorderError(f"writer failed: {errors[0]!r}") from errors[0]
        for encoder in self._encoders.values():
            encoder.close(self.num_steps)
        # Closing wrote each video's last frames and its index: on disk before the seal,
        # or a power cut leaves a sealed episode whose videos do not verify.
        for cam in self.meta.cameras:
            if (video := self.path / VIDEO_DIR / f"{cam}.mp4").exists():
                fsync_path(video)
        if (self.path / VIDEO_DIR).is_dir():
            fsync_path(self.path / VIDEO_DIR)
        self._state = "finished"
        self.meta.labels = labels or Labels()
        self.meta.info.update(info or {})
        self.meta.finished_at = datetime.now(UTC)
        self.meta.status = Status.COMPLETE
        table, _ = _read_chunks(self.path)
        assert table is not None and table.num_rows == self.num_steps
        try:
            return _finalise(self.path, self.meta, table)
        finally:
            self._unlock()

    def discard(self) -> None:
        """Stop recording and delete everything written for this episode."""
        if self._state == "recording":
            self._stop_workers()
            for encoder in self._encoders.values():
                encoder.container.close()
        self._state = "discarded"
        shutil.rmtree(self.path, ignore_errors=True)
        self._unlock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # -- internals ------------------------------------------------------------------------

    def _check_recording(self) -> None:
        if self._state != "recording":
            raise RuntimeError(f"recorder is {self._state}, not recording")
        for worker in self._workers.values():
            if worker.error is not None:
                raise RecorderError(f"{worker.name} failed: {worker.error!r}") from worker.error

    def _new_buffer(self) -> dict[str, np.ndarray]:
        return {c.name: np.zeros((self.meta.fps, *c.shape), c.dtype) for c in self._columns}

    def _flush_buffer(self, rows: int) -> None:
        if rows == 0:
            return
        columns = {name: values[:rows] for name, values in self._buffer.items()}
        self._chunks.put((self._chunk_index, columns, dict(self.meta.dropped_frames)))
        self._chunk_index += 1
        self._buffer = self._new_buffer()

    def _write_chunk(self, index: int, columns: dict[str, np.ndarray],
                     dropped: dict[str, int]) -> None:
        table = steps_to_table(self.meta.schema, columns).replace_schema_metadata(
            {_DROPPED_KEY: json.dumps(dropped)})
        chunk_dir = self.path / CHUNK_DIR
        tmp = chunk_dir / f".{index:06d}.tmp"
        pq.write_table(table, tmp)
        fsync_path(tmp)
        os.replace(tmp, chunk_dir / f"{index:06d}.parquet")
        fsync_path(chunk_dir)
        # Bring the video fragments written so far to disk too, so steps and frames of the
        # same second survive a power loss together. (A video appears with its first packet.)
        for cam in self.meta.cameras:
            if (video := self.path / VIDEO_DIR / f"{cam}.mp4").exists():
                fsync_path(video)

    def _stop_workers(self) -> None:
        for items in [*self._frame_queues.values(), self._chunks]:
            items.put(None)  # blocks while a frame queue is full: the encoder drains it
        for worker in self._workers.values():
            worker.join()


def _read_chunks(partial: Path) -> tuple[pa.Table | None, dict[str, int]]:
    """The steps of the intact chunks 000000, 000001, ... up to the first missing or torn
    one, and the dropped-frame counts recorded with the last of them."""
    tables, dropped = [], {}
    index = 0
    while (file := partial / CHUNK_DIR / f"{index:06d}.parquet").exists():
        try:
            table = pq.read_table(file)
        except (OSError, pa.ArrowException):
            break
        dropped = json.loads((table.schema.metadata or {}).get(_DROPPED_KEY, b"{}"))
        tables.append(table.replace_schema_metadata(None))
        index += 1
    return (pa.concat_tables(tables) if tables else None), dropped


def _read_steps(partial: Path) -> pa.Table | None:
    try:
        return pq.read_table(partial / STEPS_FILE).replace_schema_metadata(None)
    except (OSError, pa.ArrowException):
        return None


def _finalise(partial: Path, meta: EpisodeMeta, table: pa.Table) -> Path:
    """Write steps.parquet and the sealed metadata, then move the episode into place."""
    tmp = partial / f".{STEPS_FILE}.tmp"
    pq.write_table(table, tmp, compression="zstd")
    fsync_path(tmp)
    os.replace(tmp, partial / STEPS_FILE)
    source = table.column("source").to_numpy()
    meta.num_steps = table.num_rows
    meta.num_human_steps = int((source == Source.HUMAN).sum())
    meta.interventions = intervention_segments(source)
    seal(partial, meta)
    # The sealed episode.json marks the content final; only now may the chunks go.
    return _move_into_place(partial, meta)


def _move_into_place(partial: Path, meta: EpisodeMeta) -> Path:
    shutil.rmtree(partial / CHUNK_DIR, ignore_errors=True)
    final = partial.parent / meta.episode_id
    os.rename(partial, final)
    # Only after the rename: until then the lock tells recovery the episode is in hand.
    (final / WRITER_LOCK).unlink(missing_ok=True)
    fsync_path(partial.parent)
    return final


def _lock(file: Path, block: bool) -> int | None:
    """An exclusive lock on ``file`` (created if missing): its descriptor, or None when
    another process holds it and ``block`` is false."""
    fd = os.open(file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if block else fcntl.LOCK_NB))
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _claim(directory: Path) -> tuple[str, int | None]:
    """Recovery's claim on a recorder's directory: ("claimed", lock descriptor), ("held",
    None) while a live recorder writes it, or ("lockless", None) when it has no lock file
    (a start() before its lock, or a directory written before recorders locked)."""
    if not (directory / WRITER_LOCK).exists():
        return "lockless", None
    try:
        fd = _lock(directory / WRITER_LOCK, block=False)
    except FileNotFoundError:  # finished and moved between the check and the open
        return "held", None
    return ("held", None) if fd is None else ("claimed", fd)


def recover_partials(root: Path) -> list[Path]:
    """Finalise every episode a crash left in ``<root>/.partial-*`` as status partial.

    Keeps every step of the intact chunks (all but at most the last second); videos are
    re-encoded to exactly one frame per kept step, steps whose frames were lost repeating
    the last decodable frame (counted as dropped). Safe to run again after a crash of its
    own; episodes that live recorders are writing (in this or another process) are left
    alone.
    """
    root = Path(root)
    for staging in root.glob(f"{STAGING_PREFIX}*"):
        state, fd = _claim(staging)
        if state == "held":
            continue  # a start() under way
        if state == "lockless":
            try:
                if time.time() - staging.stat().st_mtime < STAGING_GRACE_S:
                    continue  # its start() may not have taken the lock yet
            except FileNotFoundError:
                continue
        shutil.rmtree(staging, ignore_errors=True)  # a start() that never finished: no steps
        if fd is not None:
            os.close(fd)
    recovered = []
    for partial in sorted(p for p in root.glob(f"{PARTIAL_PREFIX}*") if p.is_dir()):
        state, fd = _claim(partial)
        if state == "held":
            continue  # being recorded right now
        try:
            found = _recover(partial)
        finally:
            if fd is not None:
                os.close(fd)
        if found is not None:
            recovered.append(found)
    return recovered


def _recover(partial: Path) -> Path | None:
    try:
        meta = read_meta(partial)
    except MetadataError:
        return None  # not ours: start() always writes metadata before the rename
    if meta.content_hash is not None and verify(partial):
        return _move_into_place(partial, meta)  # crashed inside _finalise
    table, dropped = None, {}
    if meta.content_hash is not None:
        # Sealed, and yet it does not verify (a video torn by a power cut): the sealed
        # steps file holds every step, whatever its chunks' removal left of them.
        table, dropped = _read_steps(partial), dict(meta.dropped_frames)
        if table is not None and table.num_rows != meta.num_steps:
            table = None
    if table is None:
        table, dropped = _read_chunks(partial)
    if table is None:
        shutil.rmtree(partial)  # died within its first second: no step to keep
        return None
    num_steps = table.num_rows
    for cam, (h, w) in meta.cameras.items():
        lost = _rewrite_video(partial / VIDEO_DIR / f"{cam}.mp4", meta.fps, h, w, num_steps)
        meta.dropped_frames[cam] = dropped.get(cam, 0) + lost
    meta.status = Status.PARTIAL
    meta.finished_at = None  # unknown: the recorder died
    meta.info["recovered_at"] = datetime.now(UTC).isoformat()
    return _finalise(partial, meta, table)


def _rewrite_video(file: Path, fps: int, height: int, width: int, num_frames: int) -> int:
    """Re-encode the readable frames of a crashed video to exactly num_frames frames;
    returns how many had to be filled in."""
    tmp = file.with_name(f".{file.name}.tmp")
    encoder = _VideoEncoder(tmp, fps, height, width)
    for index, image in enumerate(_readable_frames(file, num_frames)):
        encoder.write(index, image)
    decoded = encoder.count
    encoder.close(num_frames)
    fsync_path(tmp)
    os.replace(tmp, file)
    fsync_path(file.parent)
    return num_frames - decoded


def _readable_frames(file: Path, limit: int) -> Iterator[np.ndarray]:
    """Up to `limit` frames, stopping at the first undecodable byte (a torn fragment)."""
    if limit == 0:
        return
    try:
        with av.open(str(file)) as container:
            for count, frame in enumerate(container.decode(video=0), 1):
                yield frame.to_ndarray(format="rgb24")
                if count == limit:
                    return
    except (av.FFmpegError, OSError, IndexError):
        return
