"""The episode format: round trip, hash, validation, pack/unpack (real files, real PyAV)."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
import tracemalloc
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from contract.episode import (
    MAX_ARCHIVE_MEMBERS,
    MAX_FIELD_VALUES,
    MAX_STEPS,
    SCHEMA_VERSION,
    EpisodeMeta,
    EpisodeSchema,
    Labels,
    MemberMissing,
    MetadataError,
    Mode,
    Source,
    Status,
    UnpackError,
    intervention_segments,
    load_episode,
    pack,
    read_member,
    read_meta,
    seal,
    unpack,
    unpack_file,
    validate_episode,
    verify,
)
from contract.recorder import EpisodeRecorder

FPS = 10
CAMERAS = {"left": (32, 48), "right": (16, 32)}
SCHEMA = EpisodeSchema.of(
    follower_position=("float32", (17,)),
    leader_position=("float32", (17,)),
    base_pose=("float64", (3,)),
    action=("float32", (17,)),
    proposal=("float32", (17,)),
    contact=("bool", (2, 2)),
    gripper=("float32", ()),
)
SOURCES = [Source.POLICY] * 5 + [Source.HUMAN] * 4 + [Source.POLICY] * 6 + [Source.NONE] * 2 + \
    [Source.HUMAN] * 3 + [Source.POLICY] * 3 + [Source.HUMAN] * 2


def make_step(i: int) -> dict[str, object]:
    rng = np.random.default_rng(i)
    human = SOURCES[i] == Source.HUMAN
    return {
        "t": i / FPS,
        "source": SOURCES[i],
        "mode": Mode.TELEOP if human else Mode.POLICY,
        "follower_position": rng.normal(size=17).astype(np.float32),
        "leader_position": rng.normal(size=17).astype(np.float32),
        "base_pose": rng.normal(size=3),
        "action": rng.normal(size=17).astype(np.float32),
        "proposal": np.full(17, np.nan, np.float32) if i % 7 == 0 else
        rng.normal(size=17).astype(np.float32),
        "contact": rng.random((2, 2)) > 0.5,
        "gripper": np.float32(i / 10),
    }


def make_frames(i: int) -> dict[str, np.ndarray]:
    return {cam: np.full((h, w, 3), (8 * i) % 256, np.uint8) for cam, (h, w) in CAMERAS.items()}


def record(root: Path, steps: int = len(SOURCES)) -> Path:
    recorder = EpisodeRecorder(root, SCHEMA, task="pick", session_id="session-1", round_id="r2",
                               policy_id="policy-7", operator="alice", seed=3, fps=FPS,
                               cameras=CAMERAS, info={"sim": True}, realtime=False)
    recorder.start()
    for i in range(steps):
        recorder.append(make_step(i), make_frames(i))
    return recorder.finish(Labels(success=False, subtasks={"grasp": True, "place": False},
                                  notes="dropped the beam"), info={"reward": 0.25})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("episodes"))


@pytest.fixture
def episode(recorded: Path, tmp_path: Path) -> Path:
    """A private copy that a test may damage."""
    return Path(shutil.copytree(recorded, tmp_path / recorded.name))


# -- round trip ---------------------------------------------------------------------------


def test_round_trip_of_all_columns_and_metadata(recorded: Path) -> None:
    ep = load_episode(recorded)
    n = len(SOURCES)
    expected = [make_step(i) for i in range(n)]
    assert set(ep.steps) == {"step", "t", "source", "mode", *(c.name for c in SCHEMA.fields)}
    np.testing.assert_array_equal(ep.steps["step"], np.arange(n))
    for name in ["t", "source", "mode", *(c.name for c in SCHEMA.fields)]:
        want = np.stack([np.asarray(s[name]) for s in expected])
        np.testing.assert_array_equal(ep.steps[name], want.astype(ep.steps[name].dtype))
    assert ep.steps["contact"].shape == (n, 2, 2) and ep.steps["contact"].dtype == bool
    assert ep.steps["gripper"].shape == (n,)

    m = ep.meta
    assert (m.task, m.session_id, m.round_id, m.policy_id, m.operator, m.seed, m.fps) == (
        "pick", "session-1", "r2", "policy-7", "alice", 3, FPS)
    assert m.schema == SCHEMA and m.cameras == CAMERAS and m.schema_version == SCHEMA_VERSION
    assert m.status is Status.COMPLETE and m.finished_at is not None
    assert m.labels == Labels(False, {"grasp": True, "place": False}, False, "dropped the beam")
    assert m.info == {"sim": True, "reward": 0.25}
    assert m.num_steps == n and m.num_human_steps == SOURCES.count(Source.HUMAN)
    assert m.interventions == [(5, 9), (23, 25)]  # the run after NONE is no take-over
    assert m.dropped_frames == {"left": 0, "right": 0}
    assert verify(recorded) and validate_episode(recorded) == []


def test_video_frames_are_lazy_and_aligned_with_steps(recorded: Path) -> None:
    ep = load_episode(recorded)
    video = ep.video("left")
    assert len(video) == len(SOURCES)
    frames = list(video)
    assert len(frames) == len(SOURCES) and frames[0].shape == (32, 48, 3)
    assert frames[0].dtype == np.uint8
    for i in (0, 11, len(SOURCES) - 1):  # random access seeks to the keyframe before i
        assert abs(float(video[i].mean()) - (8 * i) % 256) < 3
        np.testing.assert_array_equal(video[i], frames[i])
    assert ep.video("right")[3].shape == (16, 32, 3)


# -- pure functions (property tests) ----------------------------------------------------


def reference_segments(source: list[int]) -> list[tuple[int, int]]:
    """Take-overs read one step at a time: from the first step a person takes part in (blend
    or human) right after the policy's, to its last human step before nobody takes part."""
    taking_part = (Source.HUMAN, Source.BLEND)
    segments: list[tuple[int, int]] = []
    start, last_human = None, None
    for i, s in enumerate([*source, Source.NONE]):
        if start is None:
            if s in taking_part and i > 0 and source[i - 1] == Source.POLICY:
                start, last_human = i, (i if s == Source.HUMAN else None)
        elif s == Source.HUMAN:
            last_human = i
        elif s != Source.BLEND:
            if last_human is not None:
                segments.append((start, last_human + 1))
            start = None
    return segments


@given(st.lists(st.sampled_from(list(Source)), max_size=200))
def test_intervention_segments_match_a_step_by_step_reading(source: list[Source]) -> None:
    segments = intervention_segments(np.array(source, np.uint8))
    assert segments == reference_segments([int(s) for s in source])
    for start, end in segments:
        assert all(s in (Source.HUMAN, Source.BLEND) for s in source[start:end])
        assert source[end - 1] == Source.HUMAN  # it ends with the person's last step
        rest = source[end:]
        after = next((k for k, s in enumerate(rest) if s not in (Source.HUMAN, Source.BLEND)),
                     len(rest))
        assert Source.HUMAN not in rest[:after]  # maximal: only the hand-back's blend follows
        assert start > 0 and source[start - 1] == Source.POLICY


def test_intervention_segments_examples() -> None:
    H, P, N, B = Source.HUMAN, Source.POLICY, Source.NONE, Source.BLEND
    assert intervention_segments([]) == []
    assert intervention_segments([H, H, H]) == []  # a demonstration overrules no policy
    assert intervention_segments([H, H, P, H, N, H, P, P, H]) == [(3, 4), (8, 9)]
    # The hand-over's blend opens the take-over; the blend handing back is the policy's.
    assert intervention_segments([P, B, B, H, H, B, B, P]) == [(1, 5)]
    assert intervention_segments([B, B, H, H, P]) == []  # a demonstration's start blend
    assert intervention_segments([P, B, B, P]) == []  # let go within the blend


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(), inner, max_size=3),
    max_leaves=10)
names = st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True).filter(
    lambda n: n not in {"step", "t", "source", "mode"})
cameras = st.dictionaries(st.from_regex(r"[a-z][a-z0-9_-]{0,8}", fullmatch=True),
                          st.tuples(st.integers(1, 500), st.integers(1, 500)).map(
                              lambda hw: (2 * hw[0], 2 * hw[1])), max_size=3)
times = st.datetimes(timezones=st.just(UTC))
metas = st.builds(
    EpisodeMeta,
    episode_id=st.uuids().map(str), task=st.text(), session_id=st.text(),
    round_id=st.none() | st.text(), operator=st.text(), fps=st.integers(1, 1000),
    schema=st.dictionaries(names, st.tuples(st.sampled_from(["float32", "uint8", "bool"]),
                                            st.lists(st.integers(1, 9), max_size=3).map(tuple)),
                           max_size=4).map(lambda f: EpisodeSchema.of(**f)),
    cameras=cameras, created_at=times, policy_id=st.none() | st.text(),
    seed=st.none() | st.integers(), finished_at=st.none() | times,
    status=st.sampled_from(Status),
    labels=st.builds(Labels, success=st.none() | st.booleans(),
                     subtasks=st.dictionaries(st.text(), st.none() | st.booleans()),
                     discarded=st.booleans(), notes=st.text()),
    info=st.dictionaries(st.text(), json_values, max_size=4),
    num_steps=st.integers(0, 10**6), num_human_steps=st.integers(0, 10**6),
    interventions=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 10**6))),
    dropped_frames=st.dictionaries(st.text(), st.integers(0, 10**6)),
    total_bytes=st.integers(0, 10**12),
    content_hash=st.none() | st.text(alphabet="0123456789abcdef", min_size=64, max_size=64),
)


@settings(max_examples=150)
@given(metas)
def test_metadata_json_round_trip(meta: EpisodeMeta) -> None:
    text = json.dumps(meta.to_json(), allow_nan=False)
    assert EpisodeMeta.from_json(json.loads(text)) == meta


@pytest.mark.parametrize("change", [
    {"schema_version": SCHEMA_VERSION + 1}, {"fps": "30"}, {"num_steps": True},
    {"created_at": "yesterday"}, {"created_at": "2024-01-01T00:00:00"}, {"status": "done"},
    {"cameras": {"left": [31, 48]}}, {"surprise": 1}, {"labels": {"success": None}},
])
def test_bad_metadata_is_refused_with_a_reason(change: dict[str, object]) -> None:
    meta = EpisodeMeta("id", "pick", "s", None, "op", 30, SCHEMA, {}, datetime.now(UTC))
    with pytest.raises(MetadataError):
        EpisodeMeta.from_json(meta.to_json() | change)


# -- content hash and validation ----------------------------------------------------------


@pytest.mark.parametrize("rel", ["steps.parquet", "videos/left.mp4", "videos/right.mp4"])
def test_hash_changes_when_any_data_byte_changes(episode: Path, rel: str) -> None:
    file = episode / rel
    data = bytearray(file.read_bytes())
    for offset in (0, len(data) // 2, len(data) - 1):
        damaged = data.copy()
        damaged[offset] ^= 0x01
        file.write_bytes(damaged)
        assert not verify(episode)
        assert any("hash" in p for p in validate_episode(episode))
    file.write_bytes(data)
    assert verify(episode)


def test_hash_covers_the_metadata_but_not_its_formatting(episode: Path) -> None:
    raw = json.loads((episode / "episode.json").read_text())
    (episode / "episode.json").write_text(json.dumps(raw))  # other whitespace
    assert verify(episode)
    raw["labels"]["success"] = True
    (episode / "episode.json").write_text(json.dumps(raw))
    assert not verify(episode)
    assert validate_episode(episode) == ["content hash mismatch: files or metadata changed"]


def assert_problem(episode: Path, *words: str) -> None:
    problems = validate_episode(episode)
    assert any(all(w in p for w in words) for p in problems), problems


def test_validate_reports_truncated_and_corrupt_parquet(episode: Path) -> None:
    steps = episode / "steps.parquet"
    data = steps.read_bytes()
    steps.write_bytes(data[: len(data) // 2])
    assert_problem(episode, "steps.parquet", "unreadable")
    steps.write_bytes(b"PAR1" + bytes(200) + b"PAR1")
    assert_problem(episode, "steps.parquet", "unreadable")


def test_validate_reports_a_missing_video(episode: Path) -> None:
    (episode / "videos" / "right.mp4").unlink()
    assert_problem(episode, "missing videos/right.mp4")


def test_validate_reports_a_frame_count_mismatch(episode: Path, tmp_path: Path) -> None:
    shorter = record(tmp_path / "short", steps=12)
    shutil.copy(shorter / "videos" / "left.mp4", episode / "videos" / "left.mp4")
    assert_problem(episode, "video left has 12 frames for 25 steps")


def test_validate_reports_a_schema_mismatch(episode: Path, tmp_path: Path) -> None:
    raw = json.loads((episode / "episode.json").read_text())
    raw["schema"][0]["shape"] = [16]
    (episode / "episode.json").write_text(json.dumps(raw))
    assert_problem(episode, "does not match the declared schema")


def test_a_recording_that_counted_its_demonstration_as_a_take_over_stays_valid(
        tmp_path: Path) -> None:
    """Before 2026-12-20 a human run from the first step counted as an intervention; such
    recordings may still wait in an outbox and must not be refused on upload."""
    H, P = Source.HUMAN, Source.POLICY
    recorder = EpisodeRecorder(tmp_path, SCHEMA, task="pick", session_id="s", fps=FPS,
                               operator="alice", cameras={}, realtime=False)
    recorder.start()
    for i, source in enumerate([H, H, H, P, P, H, H]):
        recorder.append({**make_step(i), "source": source}, {})
    demo = recorder.finish(Labels(success=True))
    assert read_meta(demo).interventions == [(5, 7)]
    for declared, valid in (([(0, 3), (5, 7)], True), ([(0, 2), (5, 7)], False)):
        seal(demo, replace(read_meta(demo), interventions=declared))  # as it was recorded
        problems = validate_episode(demo)
        assert (problems == []) is valid, problems
        assert valid or "interventions do not match the source column" in problems


def test_the_persons_share_of_a_step_must_agree_with_who_drove(tmp_path: Path) -> None:
    """A hand-over's blend steps carry the person's share of their mixed action; all of a
    HUMAN step's and none of a POLICY step's is the person's, and a blend's lies between."""
    P, B, H = Source.POLICY, Source.BLEND, Source.HUMAN
    schema = EpisodeSchema.of(human_share=("float32", (1,)))

    def recorded(name: str, shares: list[float]) -> list[str]:
        recorder = EpisodeRecorder(tmp_path / name, schema, task="pick", session_id="s",
                                   operator="a", fps=FPS, cameras={}, realtime=False)
        recorder.start()
        for i, (source, share) in enumerate(zip([P, B, B, H, H, B, P], shares, strict=True)):
            recorder.append({"t": i / FPS, "source": source, "mode": Mode.TELEOP,
                             "human_share": np.array([share])}, {})
        path = recorder.finish(Labels(success=True))
        meta = read_meta(path)
        assert (meta.num_human_steps, meta.interventions) == (2, [(1, 5)])
        return validate_episode(path)

    assert recorded("honest", [0, 0.2, 0.9, 1, 1, 0.5, 0]) == []
    assert recorded("blend-outside", [0, 1.5, 0.9, 1, 1, 0.5, 0]) == [
        "human_share of a blend step is outside [0, 1]"]
    assert recorded("human-not-whole", [0, 0.2, 0.9, 0.7, 1, 0.5, 0]) == [
        "human_share disagrees with the source column (1 for HUMAN, 0 for POLICY and NONE)"]
    assert recorded("policy-share", [0.1, 0.2, 0.9, 1, 1, 0.5, 0]) != []


def test_validate_reports_tampered_counts(episode: Path) -> None:
    raw = json.loads((episode / "episode.json").read_text())
    raw["interventions"] = [[0, 1]]
    (episode / "episode.json").write_text(json.dumps(raw))
    assert "interventions do not match the source column" in validate_episode(episode)
    raw["num_steps"] = 24
    (episode / "episode.json").write_text(json.dumps(raw))
    problems = validate_episode(episode)
    # Steps its metadata does not describe are not decoded at all: the row count is the
    # one problem the steps report.
    assert [p for p in problems if "steps.parquet" in p or "column" in p] == [
        "steps.parquet has 25 rows, metadata says 24"]
    assert "video left has 25 frames for 24 steps" in problems


def test_a_field_wider_than_a_step_may_hold_is_refused_from_the_metadata() -> None:
    EpisodeSchema.of(wide=("float32", (MAX_FIELD_VALUES,)))
    with pytest.raises(ValueError, match=f"more than a field may hold \\({MAX_FIELD_VALUES}\\)"):
        EpisodeSchema.of(wide=("float32", (MAX_FIELD_VALUES + 1,)))
    with pytest.raises(MetadataError, match="more than a field may hold"):
        EpisodeSchema.from_json([{"name": "wide", "dtype": "float64",
                                  "shape": [1000, 1000]}])


def test_steps_too_big_decoded_are_refused_from_the_footer_before_a_row_is_read(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Within the step cap and each field within its width, a file can still decode to
    more than an episode may take: rows times the schema's widths is known exactly from the
    footer (columns are fixed-size), and is held against the cap before reading."""
    import contract.episode as episode_format

    wide = EpisodeSchema.of(wide=("float64", (MAX_FIELD_VALUES,)))
    recorder = EpisodeRecorder(tmp_path, wide, task="pick", session_id="s", operator="a",
                               fps=FPS, cameras={})
    recorder.start()
    for i in range(40):
        recorder.append({"t": i / FPS, "source": Source.HUMAN, "mode": Mode.TELEOP,
                         "wide": np.zeros(MAX_FIELD_VALUES)}, {})
    path = recorder.finish(Labels(success=True))
    assert validate_episode(path) == []
    step_bytes = 8 * MAX_FIELD_VALUES + 8 + 8 + 1 + 1  # the field, step, t, source, mode
    assert wide.step_bytes == step_bytes
    monkeypatch.setattr(episode_format, "MAX_STEPS_BYTES", 39 * step_bytes)
    monkeypatch.setattr(episode_format.pq.ParquetFile, "read", _never_decoded)
    [problem] = validate_episode(path)
    assert problem.startswith("steps.parquet would take 1 MiB decoded, more than an episode "
                              "may")


def _never_decoded(*_: object, **__: object) -> None:
    raise AssertionError("the steps were decoded")


@pytest.mark.parametrize("content", [b"", b"{", b"[]", b'{"schema_version": 1}', b"\xff\xfe"])
def test_validate_reports_bad_metadata(episode: Path, content: bytes) -> None:
    (episode / "episode.json").write_bytes(content)
    assert_problem(episode, "bad metadata")
    assert not verify(episode)


def test_validate_never_raises_on_garbage(episode: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for file in ["steps.parquet", "videos/left.mp4"]:
        (episode / file).write_bytes(rng.bytes(3000))
    (episode / "chunks").mkdir()
    (episode / "chunks" / "000000.parquet").write_bytes(b"x")
    problems = validate_episode(episode)
    assert any("unexpected file chunks/000000.parquet" in p for p in problems)
    assert any("video left unreadable" in p for p in problems)
    assert validate_episode(tmp_path / "nothing") == [f"{tmp_path / 'nothing'} is not a directory"]


# -- pack / unpack --------------------------------------------------------------------


def test_pack_leaves_out_the_outbox_marks(recorded: Path) -> None:
    """A crash between the recorder's rename and its unlock leaves the writer's lock in the
    finished folder; the uploader's marks live there too. None is part of the episode."""
    data = pack(recorded)
    for mark in (".writer.lock", ".uploaded", ".rejected"):
        (recorded / mark).write_text("x")
    try:
        assert pack(recorded) == data
    finally:
        for mark in (".writer.lock", ".uploaded", ".rejected"):
            (recorded / mark).unlink()


def test_pack_is_deterministic_and_unpack_round_trips(recorded: Path, tmp_path: Path) -> None:
    data = pack(recorded)
    assert data == pack(recorded)
    copy = unpack(data, tmp_path / "copy", max_bytes=10**8)
    assert validate_episode(copy) == []
    assert read_meta(copy) == read_meta(recorded)
    for rel in ["episode.json", "steps.parquet", "videos/left.mp4"]:
        assert (copy / rel).read_bytes() == (recorded / rel).read_bytes()
    assert pack(copy) == data  # mtimes and owners do not leak into the archive
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        assert tar.getnames() == sorted(tar.getnames())
        assert {(m.mtime, m.uid, m.gid) for m in tar.getmembers()} == {(0, 0, 0)}


def test_one_file_is_read_out_of_an_archive_as_a_stream(recorded: Path, tmp_path: Path
                                                         ) -> None:
    (tmp_path / "a.tar").write_bytes(pack(recorded))
    for rel in ["episode.json", "steps.parquet", "videos/left.mp4"]:
        assert read_member(tmp_path / "a.tar", rel, 10**8) == (recorded / rel).read_bytes()
    with pytest.raises(MemberMissing, match=r"holds no 'videos/right_hand\.mp4'"):
        read_member(tmp_path / "a.tar", "videos/right_hand.mp4", 10**8)
    with pytest.raises(UnpackError, match="not part of the episode layout"):
        read_member(tmp_path / "a.tar", "../etc/passwd", 10**8)
    with pytest.raises(UnpackError, match="more than the limit of 10"):
        read_member(tmp_path / "a.tar", "steps.parquet", 10)
    (tmp_path / "bad.tar").write_bytes(b"garbage" * 100)
    with pytest.raises(UnpackError) as refused:
        read_member(tmp_path / "bad.tar", "steps.parquet", 10**8)
    assert not isinstance(refused.value, MemberMissing)


def tar_with(*members: tuple[tarfile.TarInfo, bytes | None]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for info, content in members:
            tar.addfile(info, None if content is None else io.BytesIO(content))
    return buffer.getvalue()


def file_member(name: str, content: bytes) -> tuple[tarfile.TarInfo, bytes]:
    info = tarfile.TarInfo(name)
    info.size = len(content)
    return info, content


def link_member(name: str, kind: bytes, target: str) -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info, None


BAD_ARCHIVES = [
    (tar_with(file_member("episode.json", b"{}"), file_member("../x", b"evil")), "traversal"),
    (tar_with(file_member("episode.json", b"{}"), file_member("videos/../../x.mp4", b"")),
     "traversal"),
    (tar_with(file_member("/etc/episode.json", b"{}")), "absolute path"),
    (tar_with(file_member("episode.json", b"{}"),
              link_member("steps.parquet", tarfile.SYMTYPE, "/etc/passwd")), "symlink"),
    (tar_with(file_member("episode.json", b"{}"),
              link_member("steps.parquet", tarfile.LNKTYPE, "episode.json")), "hard link"),
    (tar_with(file_member("episode.json", b"{}"),
              link_member("videos/left.mp4", tarfile.CHRTYPE, "")), "non-regular"),
    (tar_with(file_member("episode.json", b"{}"), file_member("notes.txt", b"")), "layout"),
    (tar_with(file_member("episode.json", b"{}"), file_member("episode.json", b"{}")),
     "duplicate"),
    (tar_with(file_member("steps.parquet", b"")), "no episode.json"),
    (tar_with(file_member("episode.json", bytes(2000))), "more than the limit"),
    (b"this is not a tar archive at all" * 40, "not an uncompressed tar"),
    (b"", "not an uncompressed tar"),
]


@pytest.mark.parametrize(("archive", "reason"), BAD_ARCHIVES)
def test_unpack_refuses_bad_archives_and_leaves_nothing(tmp_path: Path, archive: bytes,
                                                        reason: str) -> None:
    dest = tmp_path / "store" / "episode"
    (tmp_path / "store").mkdir()
    with pytest.raises(UnpackError, match=reason):
        unpack(archive, dest, max_bytes=1000)
    assert list((tmp_path / "store").iterdir()) == []
    assert not (tmp_path / "x").exists()


def test_unpack_refuses_an_oversize_episode(recorded: Path, tmp_path: Path) -> None:
    data = pack(recorded)
    with pytest.raises(UnpackError, match="more than the limit"):
        unpack(data, tmp_path / "copy", max_bytes=len(data) // 2)
    assert list(tmp_path.iterdir()) == []


def test_unpack_does_not_overwrite(recorded: Path, tmp_path: Path) -> None:
    (tmp_path / "copy").mkdir()
    with pytest.raises(UnpackError, match="already exists"):
        unpack(pack(recorded), tmp_path / "copy", max_bytes=10**8)


# -- unpack_file: the same refusals, streamed from a file ----------------------------------


class ReadOnly(io.RawIOBase):
    """A file object that can only be read front to back, like a socket."""

    def __init__(self, data: bytes) -> None:
        self._data = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any, /) -> int:
        view = memoryview(buffer).cast("B")
        chunk = self._data.read(len(view))
        view[:len(chunk)] = chunk
        return len(chunk)


def as_source(kind: str, data: bytes, tmp_path: Path) -> Path | BinaryIO:
    if kind == "path":
        (tmp_path / "archive.tar").write_bytes(data)
        return tmp_path / "archive.tar"
    return io.BufferedReader(ReadOnly(data)) if kind == "stream" else io.BytesIO(data)


@pytest.mark.parametrize("kind", ["path", "stream"])
@pytest.mark.parametrize(("archive", "reason"), BAD_ARCHIVES)
def test_unpack_file_refuses_bad_archives_and_leaves_nothing(
        tmp_path: Path, archive: bytes, reason: str, kind: str) -> None:
    source = as_source(kind, archive, tmp_path)
    (tmp_path / "store").mkdir()
    with pytest.raises(UnpackError, match=reason):
        unpack_file(source, tmp_path / "store" / "episode", max_bytes=1000)
    assert list((tmp_path / "store").iterdir()) == []
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("kind", ["path", "stream", "seekable"])
def test_unpack_file_round_trips_and_refuses_oversize(recorded: Path, tmp_path: Path,
                                                      kind: str) -> None:
    data = pack(recorded)
    (tmp_path / "store").mkdir()
    with pytest.raises(UnpackError, match="more than the limit"):
        unpack_file(as_source(kind, data, tmp_path), tmp_path / "store" / "copy",
                    max_bytes=len(data) // 2)
    assert list((tmp_path / "store").iterdir()) == []
    copy = unpack_file(as_source(kind, data, tmp_path), tmp_path / "store" / "copy",
                       max_bytes=10**8)
    assert validate_episode(copy) == [] and pack(copy) == data
    with pytest.raises(UnpackError, match="already exists"):
        unpack_file(as_source(kind, data, tmp_path), copy, max_bytes=10**8)


def test_unpack_file_refuses_a_truncated_archive(recorded: Path, tmp_path: Path) -> None:
    data = pack(recorded)
    (tmp_path / "store").mkdir()
    with pytest.raises(UnpackError, match="not an uncompressed tar"):
        unpack_file(io.BufferedReader(ReadOnly(data[:len(data) // 2])),
                    tmp_path / "store" / "copy", 10**8)
    assert list((tmp_path / "store").iterdir()) == []


def test_unpack_file_memory_stays_far_below_the_archive_size(tmp_path: Path) -> None:
    """A ~50 MB archive (layout-valid; unpack does not decode content) is extracted with a
    Python heap peak of a few MB: the archive is never held in memory."""
    video = tmp_path / "big.mp4"
    with open(video, "wb") as f:
        for i in range(50):
            f.write(np.random.default_rng(i).bytes(1 << 20))
    archive = tmp_path / "big.tar"
    with tarfile.open(archive, "w", format=tarfile.USTAR_FORMAT) as tar:
        info, content = file_member("episode.json", b"{}")
        tar.addfile(info, io.BytesIO(content))
        tar.add(video, arcname="videos/wrist.mp4")
    size = archive.stat().st_size
    assert size > 50 << 20
    tracemalloc.start()
    try:
        copy = unpack_file(archive, tmp_path / "copy", max_bytes=size)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (copy / "videos" / "wrist.mp4").stat().st_size == video.stat().st_size
    print(f"unpack_file of {size / 1e6:.1f} MB: tracemalloc peak {peak / 1e6:.2f} MB")
    assert peak < size / 10, f"peak {peak} bytes for a {size}-byte archive"


@pytest.mark.skipif(shutil.which("tar") is None, reason="needs GNU tar to write sparse files")
@pytest.mark.parametrize("tar_format", ["gnu", "pax"])
def test_a_sparse_bomb_is_refused_with_next_to_nothing_written(tmp_path: Path,
                                                              tar_format: str) -> None:
    """A few kB of archive whose steps.parquet claims 1 GiB of holes: refused before the
    holes are written out."""
    import subprocess

    src = tmp_path / "src"
    src.mkdir()
    (src / "episode.json").write_text("{}")
    with open(src / "steps.parquet", "wb") as f:
        f.truncate(1 << 30)
    archive = tmp_path / "bomb.tar"
    subprocess.run(["tar", "--sparse", f"--format={tar_format}", "-cf", str(archive), "-C",
                    str(src), "episode.json", "steps.parquet"], check=True)
    assert archive.stat().st_size < 100_000
    store = tmp_path / "store"
    store.mkdir()
    with pytest.raises(UnpackError, match=r"sparse file 'steps\.parquet' refused"):
        unpack_file(archive, store / "episode", max_bytes=4 << 30)
    assert list(store.iterdir()) == []  # nothing kept, and nothing of the holes written


def test_an_archive_of_thousands_of_members_is_refused_at_the_cap(tmp_path: Path) -> None:
    members = [file_member("episode.json", b"{}")]
    members += [file_member(f"videos/cam{i}.mp4", b"") for i in range(20_000)]
    store = tmp_path / "store"
    store.mkdir()
    with pytest.raises(UnpackError, match=f"more than {MAX_ARCHIVE_MEMBERS} members"):
        unpack(tar_with(*members), store / "episode", max_bytes=1 << 30)
    assert list(store.iterdir()) == []


def test_steps_are_checked_from_the_footer_against_a_cap(recorded: Path, tmp_path: Path
                                                         ) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(recorded, copy)
    meta = json.loads((copy / "episode.json").read_text())
    meta["num_steps"] = MAX_STEPS + 1
    (copy / "episode.json").write_text(json.dumps(meta))
    problems = validate_episode(copy)
    assert any(f"more than an episode may hold ({MAX_STEPS})" in p for p in problems), problems
