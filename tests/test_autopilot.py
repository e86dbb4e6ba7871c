"""The main job end to end: `robocopilot up --autopilot --exit-when-done` teaches `pick` by
itself through the real server, control process and training worker, with small settings;
then the store is checked against what the session says it holds."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from services import free_port
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from contract.episode import unpack_file, verify
from server.artifacts import ArtifactStore
from server.models import Episode, Policy

WARMUP = 4
PER_ROUND = 4
# Enough training for the policy to follow the demonstrations a little (a diffusion policy
# on a 2-core CPU): the second DAgger round's policy drives longer before the take-over.
# A two-level U-Net trains a step in 0.15 s on one thread, the small config's three levels
# in 0.38 s. On a 2-core VM the person's share of the two DAgger rounds' steps was 86 % then
# 47 % with these settings, 96 % then 41 % with 800 + 400 steps; with 600 + 300 steps, or
# with 800 + 400 steps of a (32, 64, 128) U-Net, it stayed at 96 %.
# The lab's preset, in its presets file: the rounds train with it by themselves.
PRESETS = """
[autopilot-test]
description = "1000 steps of a two-level U-Net, fine-tunes of 500"
finetune_steps = 500
[autopilot-test.params]
config = "small"
steps = 1000
lr = 0.003
val_fraction = 0.0
policy = { down_dims = [64, 128] }
"""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def test_autopilot_teaches_a_session_and_the_store_holds_it_all(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (tmp_path / "presets.toml").write_text(PRESETS)
    proc = subprocess.run(
        [sys.executable, "-m", "robocopilot.cli", "up", "--data-dir", str(data),
         "--port", str(free_port()), "--viser-port", str(free_port()), "--task", "pick",
         "--autopilot", "--exit-when-done", "--json", "--warmup", str(WARMUP),
         "--episodes-per-round", str(PER_ROUND), "--max-rounds", "2",
         "--training-presets", str(tmp_path / "presets.toml"), "--preset", "autopilot-test",
         # No camera video: the policy learns from joints here, and rendering and encoding
         # two cameras each step on two loaded cores slowed every episode.
         "--no-cameras", "--no-batched"],
        # One torch thread per process: beside the other tests on two cores, the worker's
        # default of one per core oversubscribes them and trains several times slower.
        env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
        timeout=1500)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])  # the JSON comes last
    rows = result["rows"]
    assert [r["kind"] for r in rows] == ["warmup", "dagger", "dagger"]
    assert [r["episodes"] for r in rows] == [WARMUP, PER_ROUND, PER_ROUND]
    warm, first, second = rows
    assert warm["human_fraction"] == 1.0 and warm["policy_id"] is None
    # Each DAgger round ran the policy trained after the round before it.
    assert first["policy_id"] == warm["trained_policy_id"]
    assert second["policy_id"] == first["trained_policy_id"] != first["policy_id"]
    assert first["interventions_per_episode"] >= 1  # the operator did step in
    # Teaching works: the second round needed the person for fewer of its steps.
    assert second["human_fraction"] < first["human_fraction"], rows
    assert "2 DAgger rounds" in result["stop_reason"]
    assert "autopilot session" in proc.stderr  # the table, on stderr beside the JSON
    # Each training job showed its progress as a bar on the way (in `up`'s output, under
    # the autopilot's name), and when it was done.
    assert re.search(r"\[autopilot\] training autopilot-round-0: \[[#.]{20}\] \d+% "
                     r"(queued|running)", proc.stdout), proc.stdout[-4000:]
    assert "training autopilot-round-0: done" in proc.stdout

    # The store: every episode's archive and every checkpoint, by content hash.
    engine = create_engine(f"sqlite:///{data / 'robocopilot.db'}")
    with Session(engine) as db:
        episodes = db.scalars(select(Episode).where(
            Episode.session_id == result["session_id"])).all()
        policies = db.scalars(select(Policy)).all()
    assert len(episodes) == WARMUP + 2 * PER_ROUND
    store = ArtifactStore(data / "artifacts")
    for episode in episodes:
        blob = store.path(episode.artifact_sha256)
        assert _sha256(blob) == episode.artifact_sha256
        unpacked = unpack_file(blob, tmp_path / "unpacked" / episode.id, 1 << 32)
        assert verify(unpacked) and unpacked.name == episode.id
    # Continual DAgger's policy to deploy: the last round's fine-tune, on everything.
    assert result["final_policy_id"] == second["trained_policy_id"] is not None
    assert {p.id for p in policies} == {warm["trained_policy_id"], first["trained_policy_id"],
                                        second["trained_policy_id"]}
    for policy in policies:
        assert _sha256(store.path(policy.checkpoint_sha256)) == policy.checkpoint_sha256
