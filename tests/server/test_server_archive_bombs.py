"""Archive bombs sent to the server: each is a 4xx within a bounded time, memory and disk,
and leaves nothing behind. Before the limits were counted on what is really written, a
5 kB sparse archive had the server write 1 GiB, a 0.5 MB parquet of 30 M rows took it
from 188 MiB to 1.8 GiB, and 20,000 empty video entries took 158 s to refuse.

The bounds are far above what a refusal costs (milliseconds, kilobytes) and far below
what the bombs cost before, so a loaded machine does not trip them and the old behaviour
could not pass them.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import tarfile
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from srvtest import auth, record_episode

from contract.episode import MAX_ARCHIVE_MEMBERS, pack
from server.models import Role
from server.settings import Settings

SECONDS = 20.0  # each refusal; the members bomb took 158 s
HEAP_BYTES = 64 << 20  # Python heap peak during a refusal
ARROW_BYTES = 64 << 20  # Arrow's allocations beyond their earlier peak (the bomb: 1.6 GiB)
WRITTEN_BYTES = 1 << 20  # on disk during a refusal (the sparse bomb: 1 GiB)


@pytest.fixture(scope="module")
def roomy(settings: Settings) -> Iterator[TestClient]:
    """The server with an upload cap the bombs fit under (they are small on the wire)."""
    from server.app import create_app

    with TestClient(create_app(settings.model_copy(update={
            "max_upload_bytes": 64 << 20}))) as client:
        yield client


@pytest.fixture(scope="module")
def session_id(roomy: TestClient, tokens: dict[Role, str]) -> str:
    made = roomy.post("/api/v1/sessions", headers=auth(tokens[Role.OPERATOR]),
                      json={"name": "bombs", "task": "pick"})
    assert made.status_code == 201, made.text
    return str(made.json()["id"])


def _disk_bytes(root: Path) -> int:
    return sum(p.stat().st_blocks * 512 for p in root.rglob("*") if p.is_file())


def _refused(client: TestClient, token: str, archive: bytes, data_dir: Path
             ) -> tuple[int, str]:
    """Uploads ``archive``; asserts the refusal's bounds; its status and detail."""
    disk_before = _disk_bytes(data_dir)
    arrow_before = pa.default_memory_pool().max_memory() or 0
    tracemalloc.start()
    started = time.monotonic()
    try:
        answer = client.post("/api/v1/episodes", content=archive, headers={
            **auth(token), "Content-Type": "application/x-tar"})
        took = time.monotonic() - started
        _, heap_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    arrow_growth = (pa.default_memory_pool().max_memory() or 0) - arrow_before
    assert 400 <= answer.status_code < 500, answer.text
    assert took < SECONDS, f"refused after {took:.1f} s"
    assert heap_peak < HEAP_BYTES, f"Python heap peak {heap_peak / 1e6:.0f} MB"
    assert arrow_growth < ARROW_BYTES, f"Arrow allocated {arrow_growth / 1e6:.0f} MB more"
    incoming = data_dir / "artifacts" / ".incoming"
    assert not incoming.exists() or not any(incoming.iterdir())  # nothing left behind
    assert _disk_bytes(data_dir) - disk_before < WRITTEN_BYTES
    print(f"refused {answer.status_code} in {took * 1e3:.0f} ms, heap peak "
          f"{heap_peak / 1e6:.1f} MB, Arrow +{arrow_growth / 1e6:.1f} MB")
    return answer.status_code, str(answer.json()["detail"])


def _episode_dir(tmp_path: Path, session_id: str) -> Path:
    return record_episode(tmp_path / "recorded", session_id)


@pytest.mark.skipif(shutil.which("tar") is None, reason="needs GNU tar to write sparse files")
def test_a_sparse_bomb_is_refused_with_next_to_nothing_written(
        roomy: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path,
        settings: Settings) -> None:
    episode = _episode_dir(tmp_path, session_id)
    with open(episode / "steps.parquet", "r+b") as f:
        f.truncate(1 << 30)  # a GiB of holes where the steps were
    archive = tmp_path / "bomb.tar"
    members = sorted(p.relative_to(episode).as_posix() for p in episode.rglob("*")
                     if p.is_file())
    subprocess.run(["tar", "--sparse", "--format=gnu", "-cf", str(archive), "-C",
                    str(episode), *members], check=True)
    assert archive.stat().st_size < 200_000
    status, detail = _refused(roomy, tokens[Role.CONTROL], archive.read_bytes(),
                              settings.data_dir)
    assert status == 422 and "sparse" in detail


def test_a_parquet_bomb_is_refused_from_its_footer(
        roomy: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path,
        settings: Settings) -> None:
    episode = _episode_dir(tmp_path, session_id)
    steps = pq.read_table(episode / "steps.parquet")
    rows = 30_000_000
    # The episode's own columns, each one value repeated: run-length encoded and
    # compressed, a few MB on disk for 30 M rows that would take GBs decoded. (Written
    # with pyarrow 27's defaults the file came to 11.9 MB; version 1 data pages with zstd
    # keep it well under the test's 8 MB.)
    bomb = pa.Table.from_arrays(
        [pa.repeat(steps.column(f.name)[0], rows).cast(f.type) for f in steps.schema],
        schema=steps.schema)
    pq.write_table(bomb, episode / "steps.parquet", row_group_size=rows, compression="zstd",
                   data_page_version="1.0")
    del bomb
    assert (episode / "steps.parquet").stat().st_size < 8 << 20
    status, detail = _refused(roomy, tokens[Role.CONTROL], pack(episode), settings.data_dir)
    assert status == 422 and f"steps.parquet has {rows} rows" in detail  # from the footer


def test_thousands_of_empty_members_are_refused_at_the_cap(
        roomy: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path,
        settings: Settings) -> None:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        meta = json.dumps({"session_id": session_id}).encode()
        info = tarfile.TarInfo("episode.json")
        info.size = len(meta)
        tar.addfile(info, io.BytesIO(meta))
        for i in range(20_000):
            tar.addfile(tarfile.TarInfo(f"videos/cam{i}.mp4"), io.BytesIO(b""))
    status, detail = _refused(roomy, tokens[Role.CONTROL], buffer.getvalue(),
                              settings.data_dir)
    assert status == 422 and f"more than {MAX_ARCHIVE_MEMBERS} members" in detail


def test_a_field_a_million_values_wide_is_refused_from_the_metadata(
        roomy: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path,
        settings: Settings) -> None:
    """Rows within the cap, but a declared field of 10^6 float64 per step: a thousand such
    rows, run-length encoded into kilobytes, would decode to 8 GB."""
    episode = _episode_dir(tmp_path, session_id)
    meta = json.loads((episode / "episode.json").read_text())
    meta["schema"].append({"name": "wide", "dtype": "float64", "shape": [1000, 1000]})
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        raw = json.dumps(meta).encode()
        info = tarfile.TarInfo("episode.json")
        info.size = len(raw)
        tar.addfile(info, io.BytesIO(raw))
        tar.add(episode / "steps.parquet", "steps.parquet")
    status, detail = _refused(roomy, tokens[Role.CONTROL], buffer.getvalue(),
                              settings.data_dir)
    assert status == 422 and "more than a field may hold" in detail


def test_the_refusals_leave_the_server_serving(roomy: TestClient, tokens: dict[Role, str],
                                               session_id: str, tmp_path: Path) -> None:
    good = pack(_episode_dir(tmp_path, session_id))
    stored = roomy.post("/api/v1/episodes", content=good, headers={
        **auth(tokens[Role.CONTROL]), "Content-Type": "application/x-tar"})
    assert stored.status_code == 201, stored.text
    assert np.isfinite(stored.json()["num_steps"])
