"""Live camera frames: a control process sends each camera's latest JPEG, the console
reads it back; kept in memory only, every bad frame refused with its reason and the last
good one kept."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from srvtest import auth, register_robot

from server.models import Role


def jpeg(value: int, size: tuple[int, int] = (24, 32)) -> bytes:
    out = io.BytesIO()
    Image.fromarray(np.full((*size, 3), value, np.uint8)).save(out, format="JPEG")
    return out.getvalue()


@pytest.fixture(scope="module")
def robot(client: TestClient, tokens: dict[Role, str]) -> dict[str, Any]:
    return register_robot(client, tokens[Role.CONTROL], "frames-robot")


def put(client: TestClient, token: str, robot_id: str, camera: str, body: bytes,
        content_type: str = "image/jpeg") -> Any:
    return client.put(f"/api/v1/robots/{robot_id}/frames/{camera}", content=body,
                      headers={**auth(token), "Content-Type": content_type})


def test_the_latest_frame_of_each_camera_is_shown_and_not_stored(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any]) -> None:
    ctl, viewer = tokens[Role.CONTROL], auth(tokens[Role.VIEWER])
    artifacts = Path(client.app.state.settings.artifacts_dir)  # type: ignore[attr-defined]
    before = sorted(artifacts.rglob("*"))
    first, second = jpeg(10), jpeg(200)
    assert put(client, ctl, robot["id"], "left_wrist", first).status_code == 204
    assert put(client, ctl, robot["id"], "right_wrist", first).status_code == 204
    assert put(client, ctl, robot["id"], "left_wrist", second).status_code == 204
    got = client.get(f"/api/v1/robots/{robot['id']}/frames/left_wrist", headers=viewer)
    assert got.status_code == 200 and got.content == second
    assert got.headers["content-type"] == "image/jpeg"
    assert got.headers["cache-control"] == "no-store" and got.headers["x-frame-seq"] == "2"
    listed = client.get(f"/api/v1/robots/{robot['id']}/frames", headers=viewer).json()
    assert [(f["camera"], f["seq"], f["size"]) for f in listed] == [
        ("left_wrist", 2, len(second)), ("right_wrist", 1, len(first))]
    assert sorted(artifacts.rglob("*")) == before  # nothing written to the store


@pytest.mark.parametrize(("camera", "body", "content_type", "status", "says"), [
    ("left_wrist", b"not an image", "image/jpeg", 422, "not a whole JPEG"),
    ("left_wrist", jpeg(5)[:-40], "image/jpeg", 422, "not a whole JPEG"),  # cut short
    ("left_wrist", b"", "image/jpeg", 422, "not a whole JPEG"),
    ("left_wrist", jpeg(5), "application/json", 415, "send the raw bytes as image/jpeg"),
    ("left_wrist", b"\xff\xd8\xff" + b"\0" * (1 << 20) + b"\xff\xd9", "image/jpeg", 413,
     "exceeds the limit of 1048576 bytes"),
    ("Left Wrist", jpeg(5), "image/jpeg", 422, "camera"),
])
def test_a_bad_frame_is_refused_and_the_last_good_one_stays(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any], camera: str,
        body: bytes, content_type: str, status: int, says: str) -> None:
    ctl, viewer = tokens[Role.CONTROL], auth(tokens[Role.VIEWER])
    good = jpeg(77)
    assert put(client, ctl, robot["id"], "left_wrist", good).status_code == 204
    refused = put(client, ctl, robot["id"], camera, body, content_type)
    assert refused.status_code == status, refused.text
    assert refused.headers["content-type"] == "application/problem+json"
    assert says in refused.text
    kept = client.get(f"/api/v1/robots/{robot['id']}/frames/left_wrist", headers=viewer)
    assert kept.content == good


def test_frames_of_what_does_not_exist_are_404_and_cameras_are_bounded(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any]) -> None:
    ctl, viewer = tokens[Role.CONTROL], auth(tokens[Role.VIEWER])
    unknown = put(client, ctl, "no-such-robot", "left_wrist", jpeg(1))
    assert unknown.status_code == 404 and "robot no-such-robot" in unknown.text
    none_yet = client.get(f"/api/v1/robots/{robot['id']}/frames/never_sent", headers=viewer)
    assert none_yet.status_code == 404
    other = register_robot(client, ctl, "many-cameras")
    for i in range(16):
        assert put(client, ctl, other["id"], f"cam{i}", jpeg(i)).status_code == 204
    too_many = put(client, ctl, other["id"], "cam16", jpeg(1))
    assert too_many.status_code == 409 and "16 cameras" in too_many.text
    assert put(client, ctl, other["id"], "cam3", jpeg(9)).status_code == 204  # known: fine


def test_a_frame_streamed_past_the_limit_is_refused(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any]) -> None:
    """No Content-Length to refuse it by: counted as it arrives."""
    ctl = tokens[Role.CONTROL]
    chunks = iter([b"\xff\xd8\xff" + b"\0" * (600 << 10), b"\0" * (600 << 10) + b"\xff\xd9"])
    refused = client.put(f"/api/v1/robots/{robot['id']}/frames/left_wrist", content=chunks,
                         headers={**auth(ctl), "Content-Type": "image/jpeg"})
    assert refused.status_code == 413 and "a frame is at most 1048576 bytes" in refused.text
