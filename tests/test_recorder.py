"""The streaming recorder: chunked writes, finish/discard, dropped frames, kill -9 recovery."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from contract.episode import (
    EpisodeSchema,
    Labels,
    Mode,
    Source,
    Status,
    load_episode,
    validate_episode,
    verify,
)
from contract.recorder import EpisodeRecorder, RecorderError, recover_partials

FPS = 10
CAMERAS = {"wrist_left": (32, 48), "wrist_right": (32, 48)}
SCHEMA = EpisodeSchema.of(follower_position=("float32", (17,)), proposal=("float32", (17,)))
REPO = Path(__file__).resolve().parents[1]


def make_recorder(root: Path, **kwargs: object) -> EpisodeRecorder:
    options: dict[str, object] = {"realtime": False} | kwargs
    return EpisodeRecorder(root, SCHEMA, task="pick", session_id="s", operator="sim", fps=FPS,
                           cameras=CAMERAS, **options)  # type: ignore[arg-type]


def step(i: int) -> dict[str, object]:
    return {"t": i / FPS, "source": Source.HUMAN if i % 10 < 3 else Source.POLICY,
            "mode": Mode.POLICY, "follower_position": np.full(17, i, np.float32),
            "proposal": np.full(17, np.nan, np.float32)}


def frames(i: int) -> dict[str, np.ndarray]:
    return {cam: np.full((h, w, 3), (5 * i) % 256, np.uint8) for cam, (h, w) in CAMERAS.items()}


def crash(recorder: EpisodeRecorder) -> None:
    """The recorder's process dies: its threads stop where they are (here after the frames
    already queued, which a live encoder would have written anyway) and the kernel drops
    its lock. Without stopping them first, recovery races an encoder still writing."""
    recorder._stop_workers()
    recorder._unlock()


def wait_for(condition: object, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_finish_writes_the_layout_and_removes_the_partial(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    partial = recorder.start()
    assert partial.name == f".partial-{recorder.meta.episode_id}"
    assert json.loads((partial / "episode.json").read_text())["status"] == "partial"
    for i in range(25):
        recorder.append(step(i), frames(i))
    # A chunk per second of steps, written in the background while recording.
    wait_for(lambda: (partial / "chunks" / "000001.parquet").exists())
    assert not (partial / "chunks" / "000002.parquet").exists()
    path = recorder.finish(Labels(success=True))
    assert path == tmp_path / recorder.meta.episode_id
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    files = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file())
    assert files == ["episode.json", "steps.parquet", "videos/wrist_left.mp4",
                     "videos/wrist_right.mp4"]
    assert validate_episode(path) == [] and verify(path)
    ep = load_episode(path)
    assert ep.meta.status is Status.COMPLETE and ep.meta.num_steps == 25
    assert ep.meta.interventions == [(10, 13), (20, 23)]  # 0-3: from the start, no take-over
    np.testing.assert_array_equal(ep.steps["follower_position"][:, 0], np.arange(25))
    assert np.isnan(ep.steps["proposal"]).all()


def test_append_checks_fields_and_frames(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    recorder.start()
    with pytest.raises(ValueError, match="follower_position"):
        recorder.append(step(0) | {"follower_position": np.zeros(16, np.float32)})
    with pytest.raises(ValueError, match="expected"):
        recorder.append(step(0) | {"typo": 1})
    with pytest.raises(ValueError, match="wrist_left"):
        recorder.append(step(0), {"wrist_left": np.zeros((32, 48, 3), np.float32)})
    with pytest.raises(ValueError, match="even"):
        EpisodeRecorder(tmp_path, SCHEMA, task="t", session_id="s", operator="o", fps=FPS,
                        cameras={"odd": (31, 48)})
    recorder.discard()


def test_missing_and_overflowing_frames_are_counted_and_filled(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path, realtime=True, queue_seconds=0.1)  # a 1-frame queue
    recorder.start()
    big = {cam: np.zeros((h, w, 3), np.uint8) for cam, (h, w) in CAMERAS.items()}
    for i in range(40):
        recorder.append(step(i), None if i == 0 else big)
    path = recorder.finish()
    meta = load_episode(path).meta
    assert all(n >= 1 for n in meta.dropped_frames.values())  # the missing first frame
    assert sum(meta.dropped_frames.values()) >= 2
    assert validate_episode(path) == []  # repeats keep frame i = step i


def test_discard_removes_everything(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    recorder.start()
    for i in range(15):
        recorder.append(step(i), frames(i))
    recorder.discard()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        recorder.append(step(15), frames(15))


def test_writer_failure_is_reported_not_hidden(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    partial = recorder.start()
    shutil.rmtree(partial / "chunks")
    with pytest.raises(RecorderError, match="chunks"):
        for i in range(100):
            recorder.append(step(i), frames(i))
            time.sleep(0.005)
    assert partial.exists()  # what was written stays for recovery


CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from tests.test_recorder import make_recorder, step, frames
    recorder = make_recorder(Path(sys.argv[1]), realtime=True)
    recorder.start()
    start = time.monotonic()
    for i in range(10**6):
        recorder.append(step(i), frames(i))
        print(i, flush=True)
        time.sleep(max(0.0, start + (i + 1) / {fps} - time.monotonic()))  # real time
""").format(fps=FPS)


def record_and_kill(root: Path, kill_after: int) -> int:
    """Record in a child process paced at FPS and SIGKILL it; returns steps it appended."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(root)], cwd=REPO,
                             stdout=subprocess.PIPE, text=True,
                             env=os.environ | {"PYTHONPATH": str(REPO)})
    assert child.stdout is not None
    appended = 0
    for line in child.stdout:
        appended = int(line) + 1
        if appended == kill_after:
            break
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    return appended


def decodable_frames(file: Path) -> int:
    count = 0
    try:
        with av.open(str(file)) as container:
            for _ in container.decode(video=0):
                count += 1
    except av.FFmpegError:
        pass
    return count


def test_recover_after_kill_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    appended = record_and_kill(tmp_path, kill_after=36)  # 3.6 s of steps
    (partial,) = tmp_path.glob(".partial-*")
    # The video writer never closed its file, yet the completed fragments decode.
    assert decodable_frames(partial / "videos" / "wrist_left.mp4") >= appended - 2 * FPS

    (path,) = recover_partials(tmp_path)
    assert not partial.exists() and path == tmp_path / partial.name.removeprefix(".partial-")
    assert validate_episode(path) == [] and verify(path)
    ep = load_episode(path)
    assert ep.meta.status is Status.PARTIAL and ep.meta.finished_at is None
    assert appended - FPS <= ep.meta.num_steps <= appended
    np.testing.assert_array_equal(ep.steps["step"], np.arange(ep.meta.num_steps))
    video = ep.video("wrist_left")
    last = ep.meta.num_steps - 1
    assert abs(float(video[last].mean()) - (5 * last) % 256) < 3 or \
        ep.meta.dropped_frames["wrist_left"] > 0
    assert recover_partials(tmp_path) == []  # idempotent


def test_recover_ignores_a_torn_last_chunk_and_gaps(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    partial = recorder.start()
    for i in range(30):
        recorder.append(step(i), frames(i))
    chunks = partial / "chunks"
    wait_for(lambda: (chunks / "000002.parquet").exists())
    crash(recorder)  # abandoned without finish()
    good = (chunks / "000002.parquet").read_bytes()
    (chunks / "000002.parquet").write_bytes(good[: len(good) // 2])  # torn
    (chunks / "000004.parquet").write_bytes(good)  # after a gap: never reached
    (path,) = recover_partials(tmp_path)
    ep = load_episode(path)
    assert ep.meta.num_steps == 20 and validate_episode(path) == []
    assert len(ep.video("wrist_right")) == 20


def sealed_not_moved(root: Path, steps: int) -> tuple[Path, Path]:
    """A finished episode put back where it was before its final rename: as if the
    recorder died after sealing it. Its final path and the partial it is now at."""
    recorder = make_recorder(root)
    recorder.start()
    for i in range(steps):
        recorder.append(step(i), frames(i))
    path = recorder.finish()
    partial = root / f".partial-{path.name}"
    path.rename(partial)
    return path, partial


def test_recover_finishes_an_interrupted_finalise(tmp_path: Path) -> None:
    # As if the crash came after sealing, before the chunks were removed and the rename.
    path, partial = sealed_not_moved(tmp_path, 12)
    (partial / "chunks").mkdir()
    (partial / "chunks" / "000000.parquet").write_bytes(b"stale")
    assert recover_partials(tmp_path) == [path]
    assert load_episode(path).meta.status is Status.COMPLETE and verify(path)


def test_a_crash_within_the_first_second_leaves_nothing(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    recorder.start()
    for i in range(3):
        recorder.append(step(i), frames(i))
    crash(recorder)
    assert recover_partials(tmp_path) == []
    assert list(tmp_path.iterdir()) == []


def test_recovery_leaves_episodes_that_live_recorders_write(tmp_path: Path) -> None:
    # Two control processes (or a pool of rollout workers) sharing one root: one starting
    # up recovers crash leftovers while the other is mid-episode.
    live = make_recorder(tmp_path)
    live.start()
    for i in range(25):
        live.append(step(i), frames(i))
    crashed = make_recorder(tmp_path)
    crashed.start()
    for i in range(25):
        crashed.append(step(i), frames(i))
    wait_for(lambda: (crashed.path / "chunks" / "000001.parquet").exists())
    crash(crashed)
    (recovered,) = recover_partials(tmp_path)
    assert recovered.name == crashed.meta.episode_id
    assert live.path.is_dir()
    for i in range(25, 30):
        live.append(step(i), frames(i))
    path = live.finish()
    assert validate_episode(path) == [] and load_episode(path).meta.num_steps == 30
    assert not (path / ".writer.lock").exists() and verify(path)


def test_finish_refuses_an_empty_episode(tmp_path: Path) -> None:
    recorder = make_recorder(tmp_path)
    recorder.start()
    with pytest.raises(ValueError, match="discard"):
        recorder.finish()
    recorder.discard()


def test_finish_puts_every_video_on_disk_before_the_episode_is_sealed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What fsync saw of each file: a video's final bytes must be synced before the sealed
    episode.json is, or a power cut leaves a sealed episode whose videos do not verify."""
    synced: list[tuple[str, int]] = []
    real_fsync = os.fsync

    def spy(fd: int) -> None:
        real_fsync(fd)
        target = os.readlink(f"/proc/self/fd/{fd}")
        synced.append((Path(target).name, os.fstat(fd).st_size))

    recorder = make_recorder(tmp_path)
    recorder.start()
    for i in range(25):
        recorder.append(step(i), frames(i))
    monkeypatch.setattr(os, "fsync", spy)
    path = recorder.finish()
    monkeypatch.undo()
    sealed = next(i for i, (name, _) in enumerate(synced) if name.startswith(".episode.json"))
    for cam in CAMERAS:
        size = (path / "videos" / f"{cam}.mp4").stat().st_size
        assert (f"{cam}.mp4", size) in synced[:sealed], (cam, size, synced)


def test_recover_keeps_a_sealed_episode_whose_video_a_power_cut_tore(tmp_path: Path) -> None:
    # As if the power went after the chunks were removed, before the rename, with the end
    # of a video never reaching the disk.
    path, partial = sealed_not_moved(tmp_path, 25)
    # The chunks' removal cut short too: a first chunk of 10 steps survived.
    (partial / "chunks").mkdir()
    pq.write_table(pq.read_table(partial / "steps.parquet").slice(0, 10),
                   partial / "chunks" / "000000.parquet")
    video = partial / "videos" / "wrist_left.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    assert not verify(partial)
    assert recover_partials(tmp_path) == [path]
    ep = load_episode(path)
    assert ep.meta.status is Status.PARTIAL and ep.meta.num_steps == 25
    assert validate_episode(path) == [] and verify(path)
    np.testing.assert_array_equal(ep.steps["follower_position"][:, 0], np.arange(25))
    assert decodable_frames(path / "videos" / "wrist_left.mp4") == 25
