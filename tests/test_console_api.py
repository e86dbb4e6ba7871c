"""The console's read-only episode view and the static console mount, over HTTP on SQLite:
per-step sources, disagreement and decimated traces; role checks; 4xx on bad ids."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from contract.episode import EpisodeSchema, Labels, Mode, Segment, Source, pack
from contract.recorder import EpisodeRecorder
from server import manage
from server.app import create_app
from server.models import Role
from server.settings import Settings

SCHEMA = EpisodeSchema.of(follower_position=("float32", (2,)), action=("float32", (2,)),
                          proposal=("float32", (2,)), takeover_segment=("uint8", (1,)))
STEPS = 40
HUMAN = range(10, 16)  # the human drives these steps
RECOVERY = range(10, 13)  # and undoes the policy's mistake in these


def record_episode(root: Path, session_id: str, round_id: str | None, steps: int = STEPS,
                   success: bool | None = None,
                   cameras: dict[str, tuple[int, int]] | None = None) -> bytes:
    """A packed episode from the real recorder; the human's action is 1 away from the
    proposal, and the policy had no proposal at step 0. Each camera's frame i is grey i*5."""
    recorder = EpisodeRecorder(root, SCHEMA, task="pick", session_id=session_id,
                               operator="sim", fps=10, cameras=cameras or {},
                               round_id=round_id, seed=1, realtime=False)
    recorder.start()
    for i in range(steps):
        human = i in HUMAN
        proposal = np.full(2, np.nan if i == 0 else i, np.float32)
        action = proposal + (np.array([1, 0], np.float32) if human else 0)
        frames = {name: np.full((h, w, 3), 5 * i, np.uint8)
                  for name, (h, w) in (cameras or {}).items()}
        segment = (Segment.RECOVERY if i in RECOVERY else Segment.CORRECTION if human
                   else Segment.NONE)
        recorder.append({"t": i / 10, "source": Source.HUMAN if human else Source.POLICY,
                         "mode": Mode.POLICY, "follower_position": np.full(2, i, np.float32),
                         "action": np.nan_to_num(action), "proposal": proposal,
                         "takeover_segment": np.array([segment], np.uint8)}, frames)
    return pack(recorder.finish(Labels(success=success, subtasks={"grasp": None,
                                                                  "place": None})))


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> Settings:
    s = Settings(data_dir=tmp_path_factory.mktemp("data"))
    manage.db_upgrade(s)
    return s


@pytest.fixture(scope="module")
def tokens(settings: Settings) -> dict[Role, str]:
    return {role: manage.create_token(settings, role, f"t-{role.value}") for role in Role}


@pytest.fixture(scope="module")
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="module")
def episode_id(client: TestClient, tokens: dict[Role, str],
               tmp_path_factory: pytest.TempPathFactory) -> str:
    op = auth(tokens[Role.OPERATOR])
    sid = client.post("/api/v1/sessions", json={"name": "s", "task": "pick"}, headers=op
                      ).json()["id"]
    archive = record_episode(tmp_path_factory.mktemp("episodes"), sid, None)
    response = client.post("/api/v1/episodes", content=archive,
                           headers=auth(tokens[Role.CONTROL]))
    assert response.status_code == 201, response.text
    return str(response.json()["id"])


def test_an_episodes_videos_are_replayed_from_its_archive(
        client: TestClient, tokens: dict[Role, str], tmp_path: Path) -> None:
    import av

    op, viewer = auth(tokens[Role.OPERATOR]), auth(tokens[Role.VIEWER])
    sid = client.post("/api/v1/sessions", json={"name": "cams", "task": "pick"}, headers=op
                      ).json()["id"]
    cameras = {"left_wrist": (32, 48), "right_wrist": (16, 16)}
    stored = client.post("/api/v1/episodes", headers=auth(tokens[Role.CONTROL]),
                         content=record_episode(tmp_path, sid, None, cameras=cameras)).json()
    base = f"/api/v1/console/episodes/{stored['id']}"
    assert client.get(f"{base}/trace", headers=viewer).json()["cameras"] == sorted(cameras)
    video = client.get(f"{base}/videos/left_wrist", headers=viewer)
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4"
    (tmp_path / "left.mp4").write_bytes(video.content)
    with av.open(str(tmp_path / "left.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == STEPS and frames[0].shape == (32, 48, 3)
    assert abs(int(frames[20].mean()) - 100) < 8  # frame i of step i
    missing = client.get(f"{base}/videos/nose", headers=viewer)
    assert missing.status_code == 404 and "video of camera nose" in missing.text
    assert client.get(f"{base}/videos/..%2Fmeta", headers=viewer).status_code in (404, 422)
    assert client.get(f"{base}/videos/left_wrist").status_code == 401
    # A stored archive that cannot be read says so, and is not "missing".
    store = client.app.state.store  # type: ignore[attr-defined]
    store.path(stored["artifact_sha256"]).write_bytes(b"garbage")
    broken = client.get(f"{base}/videos/left_wrist", headers=viewer)
    assert broken.status_code == 422 and "cannot be read" in broken.text


def test_trace_gives_every_source_run_and_the_disagreement(
        client: TestClient, tokens: dict[Role, str], episode_id: str) -> None:
    response = client.get(f"/api/v1/console/episodes/{episode_id}/trace",
                          headers=auth(tokens[Role.VIEWER]))
    assert response.status_code == 200, response.text
    trace = response.json()
    assert trace["num_steps"] == STEPS and trace["fps"] == 10
    assert trace["sources"] == [{"start": 0, "end": 10, "source": Source.POLICY},
                                {"start": 10, "end": 16, "source": Source.HUMAN},
                                {"start": 16, "end": STEPS, "source": Source.POLICY}]
    assert trace["segments"] == [{"start": 10, "end": 13, "segment": Segment.RECOVERY},
                                 {"start": 13, "end": 16, "segment": Segment.CORRECTION}]
    assert trace["steps"] == list(range(STEPS))
    disagreement = trace["disagreement"]
    assert disagreement[0] is None  # no proposal, nothing to compare
    assert disagreement[1:] == [1.0 if i in HUMAN else 0.0 for i in range(1, STEPS)]
    assert trace["traces"]["follower_position"][7] == [7.0, 7.0]
    assert set(trace["traces"]) == {"follower_position"}


def test_trace_is_decimated_but_keeps_both_ends(client: TestClient, tokens: dict[Role, str],
                                                episode_id: str) -> None:
    trace = client.get(f"/api/v1/console/episodes/{episode_id}/trace?max_points=5",
                       headers=auth(tokens[Role.VIEWER])).json()
    assert trace["steps"][0] == 0 and trace["steps"][-1] == STEPS - 1
    assert len(trace["steps"]) == len(trace["t"]) == len(trace["disagreement"]) == 5
    assert len(trace["sources"]) == 3  # runs are never decimated


@pytest.mark.parametrize("role", list(Role))
def test_every_role_may_read_a_trace(client: TestClient, tokens: dict[Role, str],
                                     episode_id: str, role: Role) -> None:
    response = client.get(f"/api/v1/console/episodes/{episode_id}/trace",
                          headers=auth(tokens[role]))
    assert response.status_code == 200


def test_trace_needs_a_token(client: TestClient, episode_id: str) -> None:
    url = f"/api/v1/console/episodes/{episode_id}/trace"
    assert client.get(url).status_code == 401
    assert client.get(url, headers=auth("rcp_not-a-token")).status_code == 401


@pytest.mark.parametrize("query, status", [("", 404), ("?max_points=1", 422),
                                           ("?max_points=x", 422)])
def test_bad_requests_get_4xx(client: TestClient, tokens: dict[Role, str], query: str,
                              status: int) -> None:
    response = client.get(f"/api/v1/console/episodes/00000000-0000-4000-8000-000000000000"
                          f"/trace{query}", headers=auth(tokens[Role.VIEWER]))
    assert response.status_code == status
    assert response.json()["detail"]


def test_console_is_served_beside_the_api(client: TestClient) -> None:
    index = client.get("/")
    assert index.status_code == 200 and "<title>RoboCopilot" in index.text
    assert index.headers["cache-control"] == "no-cache"
    script = client.get("/js/main.js")
    assert script.headers["content-type"].startswith(("text/javascript",
                                                      "application/javascript"))
    # Unchanged files revalidate cheaply.
    again = client.get("/js/main.js", headers={"If-None-Match": script.headers["etag"]})
    assert again.status_code == 304
    assert client.get("/api/v1/health").json()["status"] == "ok"
    assert client.get("/api/v1/nothing-here").status_code == 404
