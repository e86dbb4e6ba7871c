"""Durability of what the server answers as stored: a kept blob is on disk with the
directory entries that name it, and an SQLite commit is on disk before it is answered."""

from __future__ import annotations

import hashlib
import os
from itertools import count
from pathlib import Path

import pytest
from sqlalchemy import text

import server.artifacts as artifacts
from server.artifacts import ArtifactStore, Staged
from server.db import make_engine


def _staged(store: ArtifactStore, content: bytes) -> Staged:
    sha = hashlib.sha256(content).hexdigest()
    path = store.incoming / sha
    path.write_bytes(content)
    return Staged(path, sha, len(content))


def test_a_kept_blob_is_synced_with_the_directories_that_name_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = ArtifactStore(tmp_path / "artifacts")
    events: list[tuple[str, Path]] = []
    rename = os.replace
    monkeypatch.setattr(artifacts, "fsync_path", lambda path: events.append(("sync", Path(path))))
    monkeypatch.setattr(artifacts.os, "replace", lambda source, target: (
        events.append(("rename", Path(target).parent)), rename(source, target))[-1])
    first = store.keep(_staged(store, b"first"))
    # A new shard directory: its entry in the root, then the rename, then the shard synced.
    assert events == [("sync", store.root), ("rename", first.parent), ("sync", first.parent)]
    assert first.read_bytes() == b"first"
    # Another blob of the same shard: only the shard's entry is new.
    shard = first.parent.name
    other = next(c for c in (b"blob %d" % i for i in count())
                 if hashlib.sha256(c).hexdigest()[:2] == shard)
    events.clear()
    second = store.keep(_staged(store, other))
    assert events == [("rename", first.parent), ("sync", first.parent)]
    assert second.read_bytes() == other
    # The same bytes again: nothing new on disk, the staged copy is gone.
    events.clear()
    again = _staged(store, b"first")
    assert store.keep(again) == first and events == [] and not again.path.exists()
    # A stored blob cut short (a disk fault): the staged bytes, proven by their hash,
    # replace it.
    first.write_bytes(b"fir")
    assert store.keep(_staged(store, b"first")) == first and first.read_bytes() == b"first"


def test_sqlite_commits_are_synced_before_they_are_answered(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'robocopilot.db'}")
    with engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL
    engine.dispose()
