"""LeRobot v3.0 export/import (contract.lerobot) and the `robocopilot export|import`
commands, checked against the sample LeRobot 0.4.4 wrote itself (tests/data)."""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from contract import lerobot
from contract.episode import EpisodeSchema, Source, load_episode, pack, validate_episode
from contract.lerobot import LeRobotError, export_lerobot, import_lerobot
from contract.recorder import EpisodeRecorder
from control.robot import models
from control.session.recording import joint_names
from control.tasks.base import ActionLayout
from robocopilot.args import UsageError
from robocopilot.lerobot_commands import add_commands

# Written by LeRobot 0.4.4 itself (LeRobotDataset.create), kept with the tests.
REFERENCE = Path(__file__).resolve().parent / "data" / "lerobot-v3-sample"
REF_CAMERA = "observation.images.wrist_left"
LAYOUT = ActionLayout.for_robot(models.follower())
N_STATE, N_ACTION = len(LAYOUT.joint_names), LAYOUT.size
NAMES = joint_names(models.follower())
FPS, SIZE = 10, (32, 32)
LENGTHS = (12, 7, 15)


def _frame(i: int, episode: int) -> np.ndarray:
    """A flat colour per step (any codec keeps it within a few levels), far from its
    neighbours' so that a shifted or repeated frame shows."""
    image = np.empty((*SIZE, 3), np.uint8)
    image[...] = (20 + 47 * i % 200, 220 - 29 * i % 180, 60 + 40 * episode)
    return image


def _record(root: Path, episode: int, length: int) -> Path:
    """Episode 1 is recorded as before take-overs had segments; the others' take-overs
    recover for two steps, then correct."""
    segments = episode != 1
    fields = dict(follower_position=("float32", (N_STATE,)), action=("float32", (N_ACTION,)),
                  proposal=("float32", (N_ACTION,)))
    if segments:
        fields["takeover_segment"] = ("uint8", (1,))
    schema = EpisodeSchema.of(**fields)
    rng = np.random.default_rng(episode)
    recorder = EpisodeRecorder(root, schema, task="pick", session_id="s", operator="op",
                               fps=FPS, cameras={"wrist_left": SIZE}, realtime=False)
    recorder.start()
    for i in range(length):
        human = length // 3 <= i < length // 3 + 4
        step = {"t": i / FPS + 0.003, "source": 2 if human else 1, "mode": 1 if human else 2,
                "follower_position": rng.normal(size=N_STATE).astype(np.float32),
                "action": rng.normal(size=N_ACTION).astype(np.float32),
                "proposal": np.zeros(N_ACTION, np.float32)}
        if segments:
            step["takeover_segment"] = np.array(
                [0 if not human else 1 if i < length // 3 + 2 else 2], np.uint8)
        recorder.append(step, {"wrist_left": _frame(i, episode)})
    return recorder.finish()


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("episodes")
    return [_record(root, e, n) for e, n in enumerate(LENGTHS)]


@pytest.fixture(scope="module")
def exported(episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_lerobot(episodes, tmp_path_factory.mktemp("export") / "ds", names=NAMES,
                          task_text="pick the beam into the bin")


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def _decode(file: Path) -> list[tuple[float, np.ndarray]]:
    with av.open(str(file)) as container:
        return [(float(f.time), f.to_ndarray(format="rgb24"))
                for f in container.decode(video=0)]


# -- layout against the reference --------------------------------------------------------


def test_layout_and_info_match_the_reference(exported: Path) -> None:
    assert _files(exported) == _files(REFERENCE) - {"README.md"}
    ours, ref = _info(exported), _info(REFERENCE)
    assert list(ours) == list(ref)
    # LeRobot's own features, and ours beside them: which part of a take-over a frame is.
    assert [k for k in ours["features"] if k != "takeover_segment"] == list(ref["features"])
    assert ours["features"]["takeover_segment"] == {"dtype": "int64", "shape": [1],
                                                    "names": None}
    for key in ("codebase_version", "chunks_size", "data_files_size_in_mb",
                "video_files_size_in_mb", "data_path", "video_path", "total_tasks"):
        assert ours[key] == ref[key], key
    assert (ours["total_episodes"], ours["total_frames"]) == (3, sum(LENGTHS))
    assert ours["splits"] == {"train": "0:3"}
    features = ours["features"]
    assert features["observation.state"]["names"] == list(LAYOUT.joint_names)
    assert features["action"]["names"] == list(LAYOUT.names)
    assert features["observation.state"]["shape"] == [N_STATE]
    for key in ("intervention", "timestamp", "frame_index", "episode_index", "index",
                "task_index"):
        assert features[key] == ref["features"][key]
    video, ref_video = features[REF_CAMERA], ref["features"][REF_CAMERA]
    assert video.keys() == ref_video.keys() and video["info"].keys() == ref_video["info"].keys()
    assert video["info"]["video.codec"] in ("av1", "h264")
    with av.open(str(exported / f"videos/{REF_CAMERA}/chunk-000/file-000.mp4")) as c:
        assert {"av1": "libdav1d", "h264": "h264"}[video["info"]["video.codec"]] == \
            c.streams.video[0].codec_context.name


def _type_shape(t: pa.DataType) -> str:
    """A type with fixed-size-list lengths left out (our robot has more joints)."""
    if pa.types.is_fixed_size_list(t):
        return f"fixed_size_list<{_type_shape(t.value_type)}>"
    if pa.types.is_list(t):
        return f"list<{_type_shape(t.value_type)}>"
    return str(t)


@pytest.mark.parametrize("rel", ["data/chunk-000/file-000.parquet",
                                 "meta/episodes/chunk-000/file-000.parquet",
                                 "meta/tasks.parquet"])
def test_parquet_columns_and_types_match_the_reference(exported: Path, rel: str) -> None:
    ours, ref = pq.read_schema(exported / rel), pq.read_schema(REFERENCE / rel)
    lerobots = [f for f in ours if "takeover_segment" not in f.name]  # ours beside theirs
    assert [f.name for f in lerobots] == ref.names
    assert [_type_shape(f.type) for f in lerobots] == [_type_shape(f.type) for f in ref]
    assert (ours.metadata or {}).keys() == (ref.metadata or {}).keys()
    if rel == "meta/tasks.parquet":
        assert json.loads(ours.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
        table = pq.read_table(exported / rel).to_pylist()
        assert table == [{"task_index": 0, "__index_level_0__": "pick the beam into the bin"}]


def test_data_rows(exported: Path, episodes: list[Path]) -> None:
    table = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    start = 0
    for index, path in enumerate(episodes):
        ep = load_episode(path)
        n = ep.meta.num_steps
        rows = table.slice(start, n)
        np.testing.assert_array_equal(lerobot._column(rows, "observation.state"),
                                      ep.steps["follower_position"])
        np.testing.assert_array_equal(lerobot._column(rows, "action"), ep.steps["action"])
        np.testing.assert_array_equal(lerobot._column(rows, "intervention"),
                                      ep.steps["source"] == Source.HUMAN)
        segment = lerobot._column(rows, "takeover_segment").reshape(n)
        if "takeover_segment" in ep.steps:
            np.testing.assert_array_equal(segment, ep.steps["takeover_segment"].reshape(n))
            assert sorted(set(segment.tolist())) == [0, 1, 2]
        else:
            assert not segment.any()  # not recorded: none
        np.testing.assert_array_equal(lerobot._column(rows, "frame_index"), np.arange(n))
        np.testing.assert_array_equal(lerobot._column(rows, "index"), start + np.arange(n))
        np.testing.assert_allclose(lerobot._column(rows, "timestamp"), np.arange(n) / FPS,
                                   atol=1e-6)
        assert set(lerobot._column(rows, "episode_index")) == {index}
        start += n


# -- statistics ----------------------------------------------------------------------------


def test_stats_reproduce_lerobots_numbers_on_the_reference() -> None:
    """Recomputed from the sample's data, the non-image statistics equal what LeRobot wrote,
    per episode and dataset-wide, to the last bit."""
    data = pq.read_table(REFERENCE / "data/chunk-000/file-000.parquet")
    per_episode = []
    for ep in pq.read_table(REFERENCE / "meta/episodes/chunk-000/file-000.parquet").to_pylist():
        rows = data.slice(ep["dataset_from_index"], ep["length"])
        stats = {}
        for key in ("observation.state", "action", "intervention", "frame_index",
                    "episode_index", "index", "task_index", "timestamp"):
            # LeRobot's timestamps are frame_index / fps in float64 until written.
            values = (np.arange(ep["length"]) / FPS if key == "timestamp"
                      else lerobot._column(rows, key))
            stats[key] = lerobot.vector_stats(values if values.ndim == 2 else values[:, None])
            for name, value in stats[key].items():
                assert np.asarray(value).tolist() == ep[f"stats/{key}/{name}"], (key, name)
        per_episode.append(stats)
    dataset = json.loads((REFERENCE / "meta/stats.json").read_text())
    for key in per_episode[0]:
        for name, value in lerobot.aggregate_stats([s[key] for s in per_episode]).items():
            np.testing.assert_allclose(np.asarray(value, float), dataset[key][name],
                                       rtol=1e-12, atol=1e-15, err_msg=f"{key} {name}")


def test_reference_image_stats_are_close_to_its_decoded_video() -> None:
    """LeRobot took image stats from the frames before AV1 (noise, which AV1 smooths, so
    only the mean survives the codec); ours come from the decoded video. Its std is 0
    (uint8 overflow); ours is the real spread."""
    frames = [f for _, f in _decode(REFERENCE / f"videos/{REF_CAMERA}/chunk-000/file-000.mp4")]
    ep = pq.read_table(REFERENCE / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    stats = lerobot.image_stats(frames[:12])
    np.testing.assert_allclose(stats["mean"], ep[f"stats/{REF_CAMERA}/mean"], atol=0.02)
    assert stats["std"].shape == (3, 1, 1) and (stats["std"] > 0.1).all()
    assert stats["count"].tolist() == [12]


def test_exported_stats_match_numpy(exported: Path, episodes: list[Path]) -> None:
    rows = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    everything = []
    for row, path in zip(rows, episodes, strict=True):
        state = load_episode(path).steps["follower_position"]
        everything.append(state)
        assert row["stats/observation.state/count"] == [len(state)]
        np.testing.assert_allclose(row["stats/observation.state/mean"], state.mean(0),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(row["stats/observation.state/std"], state.std(0),
                                   rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(row["stats/observation.state/min"], state.min(0))
        np.testing.assert_array_equal(row["stats/observation.state/max"], state.max(0))
        width = (state.max(0) - state.min(0)) / lerobot.NUM_QUANTILE_BINS
        for q in (10, 50, 90):
            # Histogram interpolation vs numpy's order statistics: within a few values' gap.
            assert (np.abs(np.array(row[f"stats/observation.state/q{q}"])
                           - np.quantile(state, q / 100, axis=0)) <= width + np.ptp(state, 0) / 2
                    ).all()
        frames = [_frame(i, row["episode_index"]) for i in range(row["length"])]
        means = np.array(row[f"stats/{REF_CAMERA}/mean"]).reshape(3)
        np.testing.assert_allclose(means, np.stack(frames).reshape(-1, 3).mean(0) / 255,
                                   atol=0.02)
        assert row["stats/intervention/mean"] == [4 / row["length"]]
    dataset = json.loads((exported / "meta/stats.json").read_text())
    assert list(dataset) == list(_info(exported)["features"])
    all_states = np.concatenate(everything)
    np.testing.assert_allclose(dataset["observation.state"]["mean"], all_states.mean(0),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dataset["observation.state"]["std"], all_states.std(0),
                               rtol=1e-4, atol=1e-5)
    assert dataset["index"]["count"] == [sum(LENGTHS)]
    assert dataset["index"]["max"] == [sum(LENGTHS) - 1]


# -- video -----------------------------------------------------------------------------------


def test_one_video_per_camera_with_episode_time_ranges(exported: Path) -> None:
    decoded = _decode(exported / f"videos/{REF_CAMERA}/chunk-000/file-000.mp4")
    assert len(decoded) == sum(LENGTHS)
    rows = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    start = 0
    for row, n in zip(rows, LENGTHS, strict=True):
        key = f"videos/{REF_CAMERA}"
        assert row[f"{key}/from_timestamp"] == pytest.approx(start / FPS)
        assert row[f"{key}/to_timestamp"] == pytest.approx((start + n) / FPS)
        inside = [f for t, f in decoded
                  if row[f"{key}/from_timestamp"] - 0.05 <= t < row[f"{key}/to_timestamp"] - 0.05]
        assert len(inside) == n
        for i, image in enumerate(inside):
            assert np.abs(image.astype(int) - _frame(i, row["episode_index"])).mean() < 8
        start += n


# -- import ------------------------------------------------------------------------------------


def test_import_the_lerobot_written_sample(tmp_path: Path) -> None:
    paths = import_lerobot(REFERENCE, tmp_path, names=NAMES, session_id="sess")
    assert len(paths) == 2
    data = pq.read_table(REFERENCE / "data/chunk-000/file-000.parquet")
    video = _decode(REFERENCE / f"videos/{REF_CAMERA}/chunk-000/file-000.mp4")
    for index, path in enumerate(paths):
        ep = load_episode(path)
        assert ep.meta.num_steps == 12 and ep.meta.session_id == "sess"
        assert ep.meta.round_id is None and ep.meta.operator == "lerobot-import"
        assert ep.meta.task == "pick the beam into the bin"
        # j1..gripper is not our robot: the state keeps LeRobot's name.
        assert {c.name for c in ep.meta.schema.fields} == {"observation_state", "action"}
        rows = data.slice(12 * index, 12)
        np.testing.assert_array_equal(ep.steps["observation_state"],
                                      lerobot._column(rows, "observation.state"))
        np.testing.assert_array_equal(ep.steps["action"], lerobot._column(rows, "action"))
        assert ep.steps["source"].tolist() == [Source.POLICY] * 6 + [Source.HUMAN] * 6
        assert ep.meta.interventions == [(6, 12)]
        assert ep.meta.cameras == {"wrist_left": (32, 32)}
        frames = list(ep.video("wrist_left"))
        assert len(frames) == 12
        for mine, (_, theirs) in zip(frames, video[12 * index:12 * index + 12], strict=True):
            # The sample is noise, which H.264 at our recorder's speed preset smooths: the
            # colour of each frame stays, pixel detail only roughly.
            assert np.abs(mine.mean((0, 1)) - theirs.mean((0, 1))).max() < 3
            assert np.abs(mine.astype(int) - theirs).mean() < 20


def test_round_trip_keeps_states_actions_intervention_and_frames(
        exported: Path, episodes: list[Path], tmp_path: Path) -> None:
    paths = import_lerobot(exported, tmp_path, names=NAMES, session_id="s2")
    assert len(paths) == len(episodes)
    for index, (back, original) in enumerate(zip(paths, episodes, strict=True)):
        a, b = load_episode(original), load_episode(back)
        assert b.meta.info["lerobot"]["episode_index"] == index
        np.testing.assert_array_equal(b.steps["follower_position"], a.steps["follower_position"])
        np.testing.assert_array_equal(b.steps["action"], a.steps["action"])
        np.testing.assert_array_equal(b.steps["source"], a.steps["source"])
        assert b.meta.interventions == a.meta.interventions
        assert validate_episode(back) == []
        if "takeover_segment" in a.steps:
            np.testing.assert_array_equal(b.steps["takeover_segment"], a.steps["takeover_segment"])
        else:
            assert not b.steps["takeover_segment"].any()
        for x, y in zip(a.video("wrist_left"), b.video("wrist_left"), strict=True):
            assert np.abs(x.astype(int) - y).mean() < 8


def test_plain_lerobot_data_without_intervention_is_all_human(
        exported: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(exported, ds)
    data_file = ds / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(data_file).drop_columns(["intervention"]), data_file)
    paths = import_lerobot(ds, tmp_path / "out", names=NAMES, session_id="s")
    assert all((load_episode(p).steps["source"] == Source.HUMAN).all() for p in paths)


@pytest.mark.parametrize("damage, message", [
    ("missing", "is not a directory"),
    ("no_info", "is not a LeRobot dataset"),
    ("version", "unsupported LeRobot codebase_version 'v2.1'"),
    ("corrupt", "cannot read data parquet"),
])
def test_bad_datasets_are_refused_clearly(exported: Path, tmp_path: Path, damage: str,
                                          message: str) -> None:
    ds = tmp_path / "ds"
    if damage != "missing":
        shutil.copytree(exported, ds)
    if damage == "no_info":
        (ds / "meta/info.json").unlink()
    elif damage == "version":
        info = _info(ds) | {"codebase_version": "v2.1"}
        (ds / "meta/info.json").write_text(json.dumps(info))
    elif damage == "corrupt":
        (ds / "data/chunk-000/file-000.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(LeRobotError, match=message):
        import_lerobot(ds, tmp_path / "out", names=NAMES, session_id="s")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_export_refuses_mixed_fps_and_a_non_empty_target(episodes: list[Path],
                                                         tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(LeRobotError, match="not empty"):
        export_lerobot(episodes, tmp_path / "full", names=NAMES)
    with pytest.raises(LeRobotError, match="no episodes"):
        export_lerobot([], tmp_path / "out", names=NAMES)


# -- the commands, against a real server database ---------------------------------------------


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="robocopilot")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    result: int = args.func(args)
    return result


def test_cli_export_and_import_through_the_server_store(
        episodes: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sqlalchemy import select

    from server import manage
    from server.api.routes.episodes import _ingest
    from server.artifacts import ArtifactStore, Staged
    from server.db import make_engine, session_factory
    from server.models import Episode, TeachingSession
    from server.settings import Settings

    monkeypatch.setenv("ROBOCOPILOT_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("ROBOCOPILOT_DATABASE_URL", raising=False)
    settings = Settings()
    manage.db_upgrade(settings)
    engine = make_engine(settings.sqlalchemy_url)
    factory = session_factory(engine)
    with factory() as db:  # the recorded episodes belong to session "s"
        db.add_all([TeachingSession(id="s", name="source", task="pick", created_by="t"),
                    TeachingSession(id="dst", name="import", task="pick", created_by="t")])
        db.commit()
    store = ArtifactStore(settings.artifacts_dir)
    for path in episodes:  # uploaded the way the server stores an upload
        data = pack(path)
        (store.incoming / path.name).write_bytes(data)
        _ingest(factory, store, Staged(store.incoming / path.name,
                                       hashlib.sha256(data).hexdigest(), len(data)),
                settings.max_upload_bytes)
    with factory() as db:  # a discarded episode stays out of the export
        db.get(Episode, episodes[1].name).discarded = True  # type: ignore[union-attr]
        db.commit()

    out = tmp_path / "export"
    assert _run(["export", "--session", "s", "--format", "lerobot", str(out)]) == 0
    info = _info(out)
    assert info["total_episodes"] == 2
    assert info["total_frames"] == LENGTHS[0] + LENGTHS[2]

    assert _run(["import", "--format", "lerobot", str(out), "--session", "dst"]) == 0
    with factory() as db:
        rows = list(db.scalars(select(Episode).where(Episode.session_id == "dst")
                               .order_by(Episode.recorded_at)))
    assert [r.num_steps for r in rows] == [LENGTHS[0], LENGTHS[2]]
    assert all(r.round_id is None and r.task == "pick" and r.operator == "lerobot-import"
               for r in rows)
    assert [r.num_human_steps for r in rows] == [4, 4]
    for row in rows:
        archive = store.path(row.artifact_sha256)
        assert hashlib.sha256(archive.read_bytes()).hexdigest() == row.artifact_sha256

    with pytest.raises(UsageError, match="unknown session nope"):
        _run(["export", "--session", "nope", "--format", "lerobot", str(tmp_path / "x")])
    with pytest.raises(UsageError, match="unknown session nope"):
        _run(["import", "--format", "lerobot", str(out), "--session", "nope"])
    with pytest.raises(UsageError, match="is not a directory"):
        _run(["import", "--format", "lerobot", str(tmp_path / "missing"), "--session", "dst"])
    with pytest.raises(UsageError, match="unknown format 'hdf5'"):
        _run(["import", "--format", "hdf5", str(out), "--session", "dst"])
    engine.dispose()


def test_cli_export_from_a_control_process_out_folder_needs_no_server(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Episodes a control process recorded with `--out`, no server session: exported from
    their folder (it failed with "unknown session local"), discarded ones left out."""
    from contract.episode import read_meta
    from control.process import ControlProcessConfig, build_control_process

    monkeypatch.setenv("ROBOCOPILOT_DATA_DIR", str(tmp_path / "no-server-here"))
    out = tmp_path / "outbox"
    process = build_control_process(ControlProcessConfig(
        task="pick", policy="scripted", operator="none", rate=250.0, episodes=3, seed=5,
        out=out))
    try:
        process.run(lambda _e: None)
    finally:
        process.close()
    recorded = sorted(p for p in out.iterdir() if (p / "episode.json").is_file())
    assert len(recorded) == 3
    meta = json.loads((recorded[1] / "episode.json").read_text())  # the operator threw it
    meta["labels"]["discarded"] = True                              # away at the robot
    (recorded[1] / "episode.json").write_text(json.dumps(meta))
    kept = [read_meta(p) for p in (recorded[0], recorded[2])]
    exported = tmp_path / "dataset"
    assert _run(["export", "--from", str(out), "--format", "lerobot", str(exported)]) == 0
    info = _info(exported)
    assert info["total_episodes"] == 2
    assert info["total_frames"] == sum(m.num_steps for m in kept)
    assert not (tmp_path / "no-server-here").exists()  # no database was made or asked
    # One episode folder on its own works too; nothing to export is said plainly.
    single = tmp_path / "single"
    assert _run(["export", "--from", str(recorded[0]), "--format", "lerobot",
                 str(single)]) == 0
    assert _info(single)["total_episodes"] == 1
    with pytest.raises(UsageError, match="no episodes to export"):
        _run(["export", "--from", str(recorded[1]), "--format", "lerobot",
              str(tmp_path / "none")])
    with pytest.raises(UsageError, match="is not a directory"):
        _run(["export", "--from", str(tmp_path / "missing"), "--format", "lerobot",
              str(tmp_path / "x")])
