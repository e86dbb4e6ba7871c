"""The artifact store's disk fills up: a real server process whose artifact directory is a
1 MiB tmpfs (in a mount namespace of its own, so nothing on the machine is touched). Uploads
that do not fit get a clear 507, leave no half-written file behind and are never served;
what was stored before stays intact, and the server keeps working."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from services import free_port
from srvtest import episode_archive

from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.system

TMPFS_BYTES = 1 << 20


def _in_namespace_with_tmpfs(mount_point: Path, command: list[str]) -> list[str]:
    """``command`` in a private mount namespace where ``mount_point`` is a small tmpfs.
    Root needs no user namespace; anyone else gets one (-r) where allowed."""
    script = (f"mount -t tmpfs -o size={TMPFS_BYTES} tmpfs {mount_point} && exec "
              + " ".join(f"'{a}'" for a in command))
    userns = [] if os.geteuid() == 0 else ["-r"]
    return ["unshare", "-m", *userns, "--propagation", "private", "sh", "-c", script]


def _namespaces_allowed(probe_dir: Path) -> bool:
    probe = subprocess.run(_in_namespace_with_tmpfs(probe_dir, ["true"]), capture_output=True)
    return probe.returncode == 0


@pytest.fixture
def full_server(tmp_path: Path) -> Iterator[dict[str, Any]]:
    probe = tmp_path / "probe"
    probe.mkdir()
    if not _namespaces_allowed(probe):
        # A container without CAP_SYS_ADMIN and without user namespaces cannot mount a
        # small disk for the server; say so rather than pass without testing anything.
        pytest.skip("mount namespaces are not permitted on this machine (unshare -m)")
    data = tmp_path / "data"
    settings = Settings(data_dir=data, max_upload_bytes=8 << 20)
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"t-{role.value}", operator="p")
              for role in (Role.CONTROL, Role.OPERATOR, Role.WORKER)}
    settings.artifacts_dir.mkdir(parents=True)
    port = free_port()
    env = {**os.environ, "ROBOCOPILOT_DATA_DIR": str(data),
           "ROBOCOPILOT_MAX_UPLOAD_BYTES": str(8 << 20)}
    proc = subprocess.Popen(
        _in_namespace_with_tmpfs(settings.artifacts_dir, [
            sys.executable, "-m", "robocopilot.cli", "server", "--port", str(port)]),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}/api/v1"
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, f"server exited: {proc.stdout.read()}"  # type: ignore[union-attr]
        try:
            if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.2)
    try:
        # The store as the server sees it, inside its mount namespace.
        store = Path(f"/proc/{proc.pid}/root") / str(settings.artifacts_dir).lstrip("/")
        yield {"url": url, "tokens": tokens, "store": store, "proc": proc}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _free(store: Path) -> int:
    st = os.statvfs(store)
    return st.f_bavail * st.f_frsize


def _blobs(store: Path) -> list[Path]:
    return [p for p in store.glob("*/*") if p.parent.name != ".incoming"]


def test_a_full_store_refuses_cleanly_and_keeps_what_it_had(full_server: dict[str, Any],
                                                            tmp_path: Path) -> None:
    url, store = full_server["url"], full_server["store"]
    worker = _auth(full_server["tokens"][Role.WORKER])
    assert os.statvfs(store).f_blocks * os.statvfs(store).f_frsize <= TMPFS_BYTES

    small = os.urandom(200_000)
    small_sha = hashlib.sha256(small).hexdigest()
    put = httpx.put(f"{url}/artifacts/{small_sha}", content=small, headers=worker, timeout=30)
    assert put.status_code == 201, put.text

    big = os.urandom(3 * TMPFS_BYTES // 2)
    big_sha = hashlib.sha256(big).hexdigest()
    full = httpx.put(f"{url}/artifacts/{big_sha}", content=big, headers=worker, timeout=30)
    assert full.status_code == 507, full.text
    assert "no room" in full.json()["detail"] and "nothing was stored" in full.json()["detail"]
    assert httpx.get(f"{url}/artifacts/{big_sha}", headers=worker).status_code == 404
    assert list((store / ".incoming").iterdir()) == []  # no half-written file left

    # An episode archive that fits as it arrives but not once unpacked for checking: fill
    # the store to leave one page more than the archive, so the unpacking runs out of room.
    operator = _auth(full_server["tokens"][Role.OPERATOR])
    control = _auth(full_server["tokens"][Role.CONTROL])
    session_id = httpx.post(f"{url}/sessions", headers=operator,
                            json={"name": "full disk", "task": "pick"}).json()["id"]
    archive = episode_archive(tmp_path / "episodes", session_id)
    page = os.statvfs(store).f_frsize
    filler = os.urandom(_free(store) - (-(-len(archive) // page) + 1) * page)
    filler_sha = hashlib.sha256(filler).hexdigest()
    assert httpx.put(f"{url}/artifacts/{filler_sha}", content=filler, headers=worker,
                     timeout=30).status_code == 201
    episode = httpx.post(f"{url}/episodes", content=archive, headers=control, timeout=30)
    assert episode.status_code == 507, episode.text
    assert httpx.get(f"{url}/episodes", headers=operator,
                     params={"session_id": session_id}).json() == []
    assert list((store / ".incoming").iterdir()) == []

    # What was stored before is whole, and the server still takes what fits.
    assert sorted(p.name for p in _blobs(store)) == sorted([small_sha, filler_sha])
    got = httpx.get(f"{url}/artifacts/{small_sha}", headers=worker, timeout=30)
    assert got.status_code == 200 and hashlib.sha256(got.content).hexdigest() == small_sha
    tiny = b"still working"
    tiny_sha = hashlib.sha256(tiny).hexdigest()
    assert httpx.put(f"{url}/artifacts/{tiny_sha}", content=tiny, headers=worker
                     ).status_code == 201
    assert full_server["proc"].poll() is None
