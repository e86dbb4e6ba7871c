"""Two ways a server could lock its lab out or fill its disk: revoking the last admin token,
and the scratch files of uploads killed mid-way (kept in the data dir's `.incoming` for
ever). On real SQLite and PostgreSQL, through a real app."""

from __future__ import annotations

import logging

import pytest
from fastapi.testclient import TestClient

from server import manage
from server.app import create_app
from server.models import Role
from server.settings import Settings


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_the_last_admin_token_cannot_be_revoked(settings: Settings) -> None:
    first = manage.create_token(settings, Role.ADMIN, "first admin", operator="ada")
    with TestClient(create_app(settings)) as client:
        listed = client.get("/api/v1/tokens", headers=_auth(first)).json()
        admins = [t for t in listed if t["role"] == "admin" and t["revoked_at"] is None]
        me = client.get("/api/v1/whoami", headers=_auth(first)).json()["token_id"]
        # Every other admin goes, then the last one is refused: it would lock everyone out.
        for t in admins:
            if t["id"] != me:
                assert client.delete(f"/api/v1/tokens/{t['id']}",
                                     headers=_auth(first)).status_code == 200
        refused = client.delete(f"/api/v1/tokens/{me}", headers=_auth(first))
        assert refused.status_code == 409
        assert "last admin" in refused.json()["detail"]
        assert client.get("/api/v1/whoami", headers=_auth(first)).status_code == 200
        # With a second admin, either may go; then the other is the last.
        second = client.post("/api/v1/tokens", json={"role": "admin", "name": "second"},
                             headers=_auth(first)).json()
        assert client.delete(f"/api/v1/tokens/{me}",
                             headers=_auth(second["token"])).status_code == 200
        assert client.get("/api/v1/whoami", headers=_auth(first)).status_code == 401
        assert client.delete(f"/api/v1/tokens/{second['id']}",
                             headers=_auth(second["token"])).status_code == 409
        # Revoking one already revoked changes nothing and is no error.
        assert client.delete(f"/api/v1/tokens/{me}",
                             headers=_auth(second["token"])).status_code == 200


def test_scratch_files_of_killed_uploads_are_swept_at_start(
        settings: Settings, caplog: pytest.LogCaptureFixture) -> None:
    with TestClient(create_app(settings)):
        pass
    incoming = settings.artifacts_dir / ".incoming"
    # What a server killed mid-upload leaves: a staged upload and a half-unpacked archive.
    (incoming / "tmpupload").write_bytes(b"x" * 300_000)
    unpacking = incoming / "tmpunpack" / "episode"
    unpacking.mkdir(parents=True)
    (unpacking / "steps.parquet").write_bytes(b"y" * 100_000)
    kept = settings.artifacts_dir / "ab"
    kept.mkdir(exist_ok=True)
    (kept / "not-scratch").write_bytes(b"z")
    with caplog.at_level(logging.INFO, logger="server.artifacts"), \
            TestClient(create_app(settings)) as client:
        assert client.get("/api/v1/health").status_code == 200
        assert list(incoming.iterdir()) == []
    assert (kept / "not-scratch").read_bytes() == b"z"  # only the scratch folder is swept
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "2 entries" in said and "400000 bytes" in said, said


def test_a_server_beside_a_running_one_leaves_its_scratch_files_alone(
        settings: Settings) -> None:
    """Two server processes on one data dir (scale-out): the second must not sweep away
    the first one's uploads in flight."""
    with TestClient(create_app(settings)):
        incoming = settings.artifacts_dir / ".incoming"
        (incoming / "in-flight").write_bytes(b"upload")
        with TestClient(create_app(settings)) as second:
            assert second.get("/api/v1/health").status_code == 200
            assert (incoming / "in-flight").read_bytes() == b"upload"
    with TestClient(create_app(settings)):  # alone again: swept
        assert not (incoming / "in-flight").exists()
