"""The REST API end to end on SQLite and PostgreSQL: role matrix over every route, the
teaching flow, uploads, and bad input (4xx with a message, nothing changed)."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from srvtest import auth, episode_archive, register_policy

from server.api.guards import has_nul
from server.api.schemas import RobotRegister
from server.models import Role
from server.settings import Settings

ANY = frozenset(Role)
A = {Role.ADMIN}
OP, CTL, WRK = A | {Role.OPERATOR}, A | {Role.CONTROL}, A | {Role.WORKER}
X = "00000000-0000-4000-8000-000000000000"
SHA = "0" * 64

# (method, path) -> roles that may call it; None: no token needed.
MATRIX: dict[tuple[str, str], frozenset[Role] | set[Role] | None] = {
    ("GET", "/api/v1/health"): None,
    ("GET", "/api/v1/whoami"): ANY,
    ("POST", "/api/v1/tokens"): A,
    ("GET", "/api/v1/tokens"): A,
    ("DELETE", "/api/v1/tokens/{token_id}"): A,
    ("POST", "/api/v1/sessions"): OP,
    ("GET", "/api/v1/sessions"): ANY,
    ("GET", "/api/v1/sessions/{session_id}"): ANY,
    ("PATCH", "/api/v1/sessions/{session_id}"): OP,
    ("POST", "/api/v1/sessions/{session_id}/rounds"): OP,
    ("GET", "/api/v1/sessions/{session_id}/rounds"): ANY,
    ("GET", "/api/v1/sessions/{session_id}/statistics"): ANY,
    ("POST", "/api/v1/rounds/{round_id}/close"): OP,
    ("POST", "/api/v1/rounds/{round_id}/next"): OP,
    ("POST", "/api/v1/episodes"): OP | CTL,
    ("GET", "/api/v1/episodes"): ANY,
    ("GET", "/api/v1/episodes/{episode_id}"): ANY,
    ("GET", "/api/v1/episodes/{episode_id}/archive"): ANY,
    ("PATCH", "/api/v1/episodes/{episode_id}/labels"): OP,
    ("PUT", "/api/v1/artifacts/{sha256}"): WRK | CTL,
    ("GET", "/api/v1/artifacts/{sha256}"): ANY,
    ("POST", "/api/v1/policies"): WRK,
    ("GET", "/api/v1/policies"): ANY,
    ("GET", "/api/v1/policies/{policy_id}"): ANY,
    ("GET", "/api/v1/policies/{policy_id}/evaluations"): ANY,
    ("POST", "/api/v1/evaluations"): WRK,
    ("POST", "/api/v1/jobs"): OP,
    ("GET", "/api/v1/jobs"): ANY,
    ("GET", "/api/v1/training/presets"): ANY,
    ("GET", "/api/v1/jobs/{job_id}"): ANY,
    ("POST", "/api/v1/jobs/claim"): WRK,
    ("POST", "/api/v1/jobs/{job_id}/heartbeat"): WRK,
    ("POST", "/api/v1/jobs/{job_id}/complete"): WRK,
    ("POST", "/api/v1/jobs/{job_id}/fail"): WRK,
    ("POST", "/api/v1/jobs/{job_id}/cancel"): OP,
    ("POST", "/api/v1/robots"): CTL,
    ("GET", "/api/v1/robots"): ANY,
    ("GET", "/api/v1/robots/{robot_id}"): ANY,
    ("POST", "/api/v1/robots/{robot_id}/heartbeat"): CTL,
    ("POST", "/api/v1/robots/{robot_id}/commands"): OP,
    ("POST", "/api/v1/robots/{robot_id}/commands/next"): CTL,
    ("GET", "/api/v1/robots/{robot_id}/commands"): ANY,
    ("POST", "/api/v1/robots/{robot_id}/view-token"): OP,
    ("PUT", "/api/v1/robots/{robot_id}/frames/{camera}"): CTL,
    ("GET", "/api/v1/robots/{robot_id}/frames"): ANY,
    ("GET", "/api/v1/robots/{robot_id}/frames/{camera}"): ANY,
    ("GET", "/api/v1/events"): ANY,
}


def test_matrix_covers_every_route(client: TestClient) -> None:
    # Every route is in the OpenAPI schema (none opts out), so it lists them all.
    schema = client.get("/openapi.json").json()
    assert {(m.upper(), p) for p, ops in schema["paths"].items() for m in ops} == set(MATRIX)


def call(client: TestClient, method: str, path: str, headers: dict[str, str]) -> int:
    url = path.format(token_id=X, session_id=X, round_id=X, episode_id=X, sha256=SHA,
                      policy_id=X, job_id=X, robot_id=X, camera="left_wrist")
    if path.endswith("/events"):
        url += "?token=" + headers.pop("Authorization", "Bearer ").split(" ", 1)[1]
        with client.stream(method, url, headers=headers) as response:
            return response.status_code  # refused before streaming, or streaming
    if method == "GET":
        return client.request(method, url, headers=headers).status_code
    return client.request(method, url, content=b"{}", headers={
        **headers, "Content-Type": "application/json"}).status_code


@pytest.mark.parametrize("route", sorted(MATRIX), ids=lambda r: f"{r[0]} {r[1]}")
def test_role_matrix(client: TestClient, tokens: dict[Role, str],
                     route: tuple[str, str]) -> None:
    method, path = route
    allowed = MATRIX[route]
    if allowed is None:
        assert call(client, method, path, {}) == 200
        return
    assert call(client, method, path, {}) == 401
    assert call(client, method, path, auth("rcp_not-a-token")) == 401
    for role in Role:
        if path.endswith("/events") and role in allowed:
            continue  # an admitted stream never ends; covered in test_events_stream
        status = call(client, method, path, auth(tokens[role]))
        if role in allowed:
            assert status not in (401, 403), (role, status)
            assert status < 500
        else:
            assert status == 403, (role, status)


def test_cors_closed_by_default(client: TestClient) -> None:
    response = client.options("/api/v1/health", headers={
        "Origin": "https://evil.example", "Access-Control-Request-Method": "GET"})
    assert "access-control-allow-origin" not in response.headers


def test_revoked_token_is_refused(client: TestClient, tokens: dict[Role, str]) -> None:
    created = client.post("/api/v1/tokens", json={"role": "viewer", "name": "tmp"},
                          headers=auth(tokens[Role.ADMIN])).json()
    assert client.get("/api/v1/whoami", headers=auth(created["token"])).status_code == 200
    client.delete(f"/api/v1/tokens/{created['id']}", headers=auth(tokens[Role.ADMIN]))
    assert client.get("/api/v1/whoami", headers=auth(created["token"])).status_code == 401


def test_login_attempts_are_rate_limited(settings: Settings, tokens: dict[Role, str]) -> None:
    from server.app import create_app

    limited = settings.model_copy(update={"login_max_failures": 5, "login_window_seconds": 60})
    with TestClient(create_app(limited)) as c:
        # The control process authenticated before the guessing started.
        assert c.get("/api/v1/whoami", headers=auth(tokens[Role.CONTROL])).status_code == 200
        answers = [c.get("/api/v1/whoami", headers=auth(f"rcp_guess{i}")).status_code
                   for i in range(8)]
        assert answers == [401] * 5 + [429] * 3
        locked = c.get("/api/v1/whoami", headers=auth("rcp_another-guess"))
        assert locked.status_code == 429 and int(locked.headers["retry-after"]) >= 1
        assert "too many unknown tokens" in locked.json()["detail"]
        # The lock-out never denies a valid token: not one used from here before (the
        # robot's own processes), nor one new to this address (a colleague behind the
        # same proxy); so nobody can lock the lab out by guessing badly.
        assert c.get("/api/v1/whoami", headers=auth(tokens[Role.CONTROL])).status_code == 200
        assert c.get("/api/v1/whoami", headers=auth(tokens[Role.OPERATOR])).status_code == 200
        assert c.get("/api/v1/whoami", headers=auth("rcp_guess")).status_code == 429
        # The event stream's query-string token is limited the same way.
        assert c.get("/api/v1/events", params={"token": "rcp_guess"}).status_code == 429


@pytest.fixture(scope="module")
def session_id(client: TestClient, tokens: dict[Role, str]) -> str:
    response = client.post("/api/v1/sessions", headers=auth(tokens[Role.OPERATOR]), json={
        "name": "test", "task": "pick",
        "stopping_rule": {"min_episodes_per_round": 1, "intervention_rounds": 1}})
    assert response.status_code == 201, response.text
    sid: str = response.json()["id"]
    return sid


def upload(client: TestClient, token: str, data: bytes, sha: str | None = None
           ) -> Any:
    params = {} if sha is None else {"sha256": sha}
    return client.post("/api/v1/episodes", content=data, params=params, headers=auth(token))


def counts(client: TestClient, token: str, session_id: str) -> tuple[int, int]:
    episodes = client.get("/api/v1/episodes", params={"session_id": session_id},
                          headers=auth(token)).json()
    return len(episodes), sum(1 for _ in (Path(client.app.state.settings.artifacts_dir)  # type: ignore[attr-defined]
                                          .glob("??/*")))


def test_teaching_flow(client: TestClient, tokens: dict[Role, str], session_id: str,
                       tmp_path: Path) -> None:
    op, ctl = auth(tokens[Role.OPERATOR]), auth(tokens[Role.CONTROL])
    policy = register_policy(client, tokens[Role.WORKER], "flow-policy")
    rnd = client.post(f"/api/v1/sessions/{session_id}/rounds", headers=op,
                      json={"kind": "dagger", "policy_id": policy["id"]}).json()
    assert rnd["index"] == 0
    data = episode_archive(tmp_path, session_id, round_id=rnd["id"],
                           cameras={"wrist": (16, 16)})
    sha = hashlib.sha256(data).hexdigest()
    first = upload(client, tokens[Role.CONTROL], data, sha)
    assert first.status_code == 201, first.text
    ep = first.json()
    assert (ep["num_steps"], ep["num_human_steps"], ep["interventions"]) == (25, 4, [[5, 9]])
    before = counts(client, tokens[Role.VIEWER], session_id)
    again = upload(client, tokens[Role.CONTROL], data)
    assert again.status_code == 200 and again.json()["id"] == ep["id"]
    assert counts(client, tokens[Role.VIEWER], session_id) == before  # stored once
    archive = client.get(f"/api/v1/episodes/{ep['id']}/archive", headers=ctl)
    assert archive.content == data
    labelled = client.patch(f"/api/v1/episodes/{ep['id']}/labels", headers=op,
                            json={"success": False, "notes": "dropped it"}).json()
    assert labelled["success"] is False and labelled["labelled_by"] == "operator-person"
    stats = client.get(f"/api/v1/sessions/{session_id}/statistics", headers=ctl).json()
    assert stats["session"]["human_step_fraction"] == pytest.approx(4 / 25)
    assert stats["rounds"][0]["stats"]["success"]["n"] == 1
    assert stats["recommendation"]["stop"] is False
    assert "judged on" in stats["recommendation"]["reason"]
    assert "DAgger round" in stats["recommendation"]["reason"]


def test_jobs_and_policies_over_http(client: TestClient, tokens: dict[Role, str],
                                     session_id: str) -> None:
    op, wrk = auth(tokens[Role.OPERATOR]), auth(tokens[Role.WORKER])
    job = client.post("/api/v1/jobs", headers=op, json={"kind": "from_scratch",
                                                        "session_id": session_id}).json()
    lease = client.post("/api/v1/jobs/claim", headers=wrk, json={"worker": "w1"})
    assert lease.status_code == 200 and lease.json()["id"] == job["id"]
    assert client.post("/api/v1/jobs/claim", headers=wrk, json={"worker": "w2"}
                       ).status_code == 204
    token = lease.json()["lease"]
    listed = client.get("/api/v1/jobs", headers=wrk).json()
    assert all("lease" not in j for j in listed)  # only the claimant ever sees the token
    beat = client.post(f"/api/v1/jobs/{job['id']}/heartbeat", headers=wrk,
                       json={"lease": token, "progress": 0.5, "log": "ep 1\n"})
    assert beat.json()["progress"] == 0.5
    other = auth(tokens[Role.ADMIN])  # another credential holding the same token
    stolen = client.post(f"/api/v1/jobs/{job['id']}/heartbeat", headers=other,
                         json={"lease": token})
    assert stolen.status_code == 409 and "another credential" in stolen.json()["detail"]
    forged = client.post(f"/api/v1/jobs/{job['id']}/complete", headers=wrk,
                         json={"lease": "guessed", "result": {}})
    assert forged.status_code == 409 and "not this job's lease" in forged.json()["detail"]
    blob = b"checkpoint bytes"
    sha = hashlib.sha256(blob).hexdigest()
    put = client.put(f"/api/v1/artifacts/{sha}", content=blob, headers=wrk)
    assert put.status_code == 201
    assert client.put(f"/api/v1/artifacts/{sha}", content=blob, headers=wrk).status_code == 200
    assert client.get(f"/api/v1/artifacts/{sha}", headers=wrk).content == blob
    episodes = [e["id"] for e in client.get("/api/v1/episodes", headers=wrk).json()]
    policy = client.post("/api/v1/policies", headers=wrk, json={
        "name": "p0", "session_id": session_id, "checkpoint_sha256": sha,
        "job_id": job["id"], "episode_ids": episodes})
    assert policy.status_code == 201, policy.text
    # Registering again (a retry whose first answer was lost) gives the same policy.
    again = client.post("/api/v1/policies", headers=wrk, json={
        "name": "p0", "session_id": session_id, "checkpoint_sha256": sha,
        "job_id": job["id"], "episode_ids": episodes})
    assert again.status_code == 200 and again.json()["id"] == policy.json()["id"]
    done = client.post(f"/api/v1/jobs/{job['id']}/complete", headers=wrk, json={
        "lease": token, "result": {"policy_id": policy.json()["id"]}})
    assert done.json()["status"] == "succeeded"
    twice = client.post(f"/api/v1/jobs/{job['id']}/complete", headers=wrk, json={
        "lease": token, "result": {}})
    assert twice.status_code == 409 and "succeeded" in twice.json()["detail"]
    ev = client.post("/api/v1/evaluations", headers=wrk, json={
        "policy_id": policy.json()["id"], "split": "test", "episodes": 10, "successes": 7})
    assert ev.status_code == 201


def test_robot_protocol(client: TestClient, tokens: dict[Role, str]) -> None:
    ctl, op = auth(tokens[Role.CONTROL]), auth(tokens[Role.OPERATOR])
    robot = client.post("/api/v1/robots", headers=ctl, json={"name": "sim-1",
                                                            "backend": "sim"}).json()
    assert client.post("/api/v1/robots", headers=ctl, json={
        "name": "sim-1", "backend": "sim"}).json()["id"] == robot["id"]
    state = {"mode": "policy", "in_control": "policy", "loop_hz": 500.0, "alerts": []}
    assert client.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl,
                       json=state).json()["state"]["mode"] == "policy"
    for kind in ("take_over", "estop"):
        client.post(f"/api/v1/robots/{robot['id']}/commands", headers=op, json={"kind": kind})
    taken = client.post(f"/api/v1/robots/{robot['id']}/commands/next", headers=ctl).json()
    assert [c["kind"] for c in taken] == ["take_over", "estop"]
    assert client.post(f"/api/v1/robots/{robot['id']}/commands/next", headers=ctl).json() == []


def test_an_episode_for_a_session_of_another_task_is_refused(
        client: TestClient, tokens: dict[Role, str]) -> None:
    """A "kitchen" session on the pick robot recorded pick episodes without a word."""
    ctl, op = auth(tokens[Role.CONTROL]), auth(tokens[Role.OPERATOR])
    robot = client.post("/api/v1/robots", headers=ctl, json={
        "name": "pick-robot", "backend": "sim", "task": "pick"}).json()
    assert robot["task"] == "pick"
    kitchen = client.post("/api/v1/sessions", headers=op,
                          json={"name": "cooking", "task": "kitchen"}).json()
    picking = client.post("/api/v1/sessions", headers=op,
                          json={"name": "picking", "task": "pick"}).json()
    commands = f"/api/v1/robots/{robot['id']}/commands"
    refused = client.post(commands, headers=op, json={
        "kind": "start_episode", "payload": {"session_id": kitchen["id"]}})
    assert refused.status_code == 409
    assert "'kitchen'" in refused.json()["detail"] and "'pick'" in refused.json()["detail"]
    missing = client.post(commands, headers=op, json={
        "kind": "start_episode", "payload": {"session_id": "no-such-session"}})
    assert missing.status_code == 409
    assert client.post(commands, headers=op, json={
        "kind": "start_episode", "payload": {"session_id": picking["id"]}}).status_code == 201
    # Nothing refused reached the robot.
    taken = client.post(f"{commands}/next", headers=ctl).json()
    assert [c["payload"]["session_id"] for c in taken] == [picking["id"]]
    with pytest.raises(ValidationError):
        RobotRegister(name="x", backend="sim", task="Pick Task")


def test_a_replay_names_a_stored_episode_of_the_robots_task(
        client: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path) -> None:
    ctl, op = auth(tokens[Role.CONTROL]), auth(tokens[Role.OPERATOR])
    episode = upload(client, tokens[Role.CONTROL], episode_archive(tmp_path, session_id))
    assert episode.status_code == 201, episode.text
    episode_id = episode.json()["id"]
    robots = {task: client.post("/api/v1/robots", headers=ctl, json={
        "name": f"{task}-replayer", "backend": "sim", "task": task}).json()
        for task in ("pick", "kitchen")}
    commands = f"/api/v1/robots/{robots['pick']['id']}/commands"
    for payload, code, words in (({}, 422, "names the episode"),
                                 ({"episode_id": 7}, 422, "names the episode"),
                                 ({"episode_id": "no-such-episode"}, 409, "does not exist")):
        refused = client.post(commands, headers=op, json={"kind": "replay_episode",
                                                          "payload": payload})
        assert refused.status_code == code and words in refused.json()["detail"], refused.text
    other = client.post(f"/api/v1/robots/{robots['kitchen']['id']}/commands", headers=op,
                        json={"kind": "replay_episode", "payload": {"episode_id": episode_id}})
    assert other.status_code == 409 and "'pick'" in other.json()["detail"]
    assert client.post(commands, headers=ctl, json={
        "kind": "replay_episode", "payload": {"episode_id": episode_id}}).status_code == 403
    assert client.post(commands, headers=op, json={
        "kind": "replay_episode", "payload": {"episode_id": episode_id}}).status_code == 201
    taken = client.post(f"{commands}/next", headers=ctl).json()
    assert [(c["kind"], c["payload"]) for c in taken] == [
        ("replay_episode", {"episode_id": episode_id})]
    assert client.post(f"/api/v1/robots/{robots['kitchen']['id']}/commands/next",
                       headers=ctl).json() == []


def tar_with(name: str, data: bytes) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def test_bad_uploads_are_refused_and_store_nothing(
        client: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path) -> None:
    token = tokens[Role.CONTROL]
    good = episode_archive(tmp_path, session_id)
    with tarfile.open(fileobj=io.BytesIO(good)) as tar:
        steps = tar.getmember("steps.parquet")  # the archive ends in zero padding: cut data
    middle = steps.offset_data + steps.size // 2
    corrupt = bytearray(good)
    corrupt[middle] ^= 0xFF
    other_session = episode_archive(tmp_path / "o", "no-such-session")
    before = counts(client, tokens[Role.VIEWER], session_id)
    cases = {
        "truncated": (good[:middle], None, 422),
        "corrupted": (bytes(corrupt), None, 422),
        "wrong hash": (good, "a" * 64, 400),
        "traversal": (tar_with("../episode.json", b"{}"), None, 422),
        "foreign file": (tar_with("evil.sh", b"rm -rf /"), None, 422),
        "not a tar": (b"hello", None, 422),
        "empty": (b"", None, 400),
        "unknown session": (other_session, None, 409),
        "oversize": (b"\0" * 2_000_001, None, 413),
    }
    for name, (data, sha, expected) in cases.items():
        response = upload(client, token, data, sha)
        assert response.status_code == expected, (name, response.text)
        assert response.json()["detail"], name
    assert counts(client, tokens[Role.VIEWER], session_id) == before
    assert list(Path(client.app.state.store.incoming).iterdir()) == []  # type: ignore[attr-defined]


def test_bad_requests_get_clear_4xx(client: TestClient, tokens: dict[Role, str],
                                    session_id: str) -> None:
    op, wrk = auth(tokens[Role.OPERATOR]), auth(tokens[Role.WORKER])
    jobs_before = client.get("/api/v1/jobs", headers=op).json()
    cases = [
        ("POST", "/api/v1/jobs", {"kind": "bogus"}, 422),
        ("POST", "/api/v1/jobs", {"kind": "finetune"}, 422),
        ("POST", "/api/v1/jobs", {"kind": "evaluate", "base_policy_id": X}, 409),
        ("POST", "/api/v1/jobs", {"kind": "from_scratch", "session_id": X}, 409),
        ("POST", f"/api/v1/jobs/{X}/cancel", None, 404),
        ("POST", "/api/v1/sessions", {"name": "x", "task": "Bad Task"}, 422),
        ("POST", "/api/v1/sessions", {"name": "x", "task": "pick",
                                      "stopping_rule": {"intervention_rounds": 0}}, 422),
        ("POST", f"/api/v1/sessions/{X}/rounds", {"kind": "dagger", "policy_id": X}, 404),
        ("POST", f"/api/v1/sessions/{session_id}/rounds", {"kind": "nope"}, 422),
        ("PATCH", f"/api/v1/episodes/{X}/labels", {"success": True}, 404),
        ("POST", f"/api/v1/robots/{X}/commands", {"kind": "dance"}, 422),
        ("GET", f"/api/v1/artifacts/{'z' * 64}", None, 422),
        ("GET", "/api/v1/jobs?status=bogus", None, 422),
        ("GET", "/api/v1/episodes?offset=99999999999999999999", None, 422),
    ]
    # NUL: PostgreSQL cannot store it and SQLite would, so both refuse it up front.
    cases += [
        ("GET", "/api/v1/episodes?session_id=a%00b", None, 422),
        ("GET", f"/api/v1/sessions/{X}%00", None, 422),
        ("POST", "/api/v1/sessions", {"name": "x", "task": "pick",
                                      "settings": {"note": "a\x00b"}}, 422),
        ("POST", "/api/v1/jobs", {"kind": "from_scratch", "session_id": session_id,
                                  "params": {"note\x00": 1}}, 422),
    ]
    for method, path, body, expected in cases:
        response = client.request(method, path, json=body, headers=op)
        assert response.status_code == expected, (path, body, response.text)
        assert response.json()["detail"]
        if "%00" in path or has_nul(body):
            assert "NUL" in response.text, response.text
    # A checkpoint never uploaded is a reference to nothing (409); a malformed hash, 422.
    for body, expected in (({"name": "p", "checkpoint_sha256": SHA}, 409),
                           ({"name": "p", "checkpoint_sha256": "xyz"}, 422)):
        assert client.post("/api/v1/policies", json=body, headers=wrk).status_code == expected
    assert client.post(f"/api/v1/jobs/{X}/complete", headers=wrk,
                       json={"lease": "t"}).status_code == 404
    assert client.post("/api/v1/sessions", content=b"{not json", headers={
        **op, "Content-Type": "application/json"}).status_code == 422
    # A body that is not JSON by its content type is refused before it is read (415); one
    # that says it is JSON but is not UTF-8 gets 422, not a 500 from decoding the echo.
    odd = client.post("/api/v1/sessions", content=b'"v\xa18\xff', headers={
        **op, "Content-Type": "text/odd"})
    assert odd.status_code == 415 and "text/odd" in odd.json()["detail"], odd.text
    odd = client.post("/api/v1/sessions", content=b'"v\xa18\xff', headers={
        **op, "Content-Type": "application/json"})
    assert odd.status_code in (400, 422) and odd.json()["detail"], odd.text
    assert client.get("/api/v1/jobs", headers=op).json() == jobs_before


def test_openapi_has_examples(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert json.dumps(schema).count('"examples"') >= 8


def _repacked(data: bytes) -> bytes:
    """The same members in reverse order with another mtime: the same episode content in
    other archive bytes (what another packer would send)."""
    members = []
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        for info in tar.getmembers():
            file = tar.extractfile(info)
            assert file is not None
            members.append((info.name, file.read()))
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name, content in reversed(members):
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(content), 0o644, 1
            tar.addfile(info, io.BytesIO(content))
    return buffer.getvalue()


def test_a_retried_upload_is_not_unpacked_again_and_stores_a_lost_blob_again(
        client: TestClient, tokens: dict[Role, str], session_id: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    import server.api.routes.episodes as route

    token, ctl = tokens[Role.CONTROL], auth(tokens[Role.CONTROL])
    data = episode_archive(tmp_path, session_id)
    first = upload(client, token, data)
    assert first.status_code == 201, first.text
    episode_id = first.json()["id"]
    blob = Path(client.app.state.store.path(hashlib.sha256(data).hexdigest()))  # type: ignore[attr-defined]
    blob.unlink()  # lost to a disk fault after the 201

    def unpacked_again(*args: object, **kwargs: object) -> None:
        raise AssertionError("a retry of the same bytes was unpacked and validated again")

    # The robot's retry sends the very same bytes (pack is deterministic): answered from
    # their hash, and the blob is back.
    with monkeypatch.context() as m:
        m.setattr(route, "unpack_file", unpacked_again)
        again = upload(client, token, data)
    assert again.status_code == 200 and again.json()["id"] == episode_id, again.text
    assert client.get(f"/api/v1/episodes/{episode_id}/archive", headers=ctl).content == data

    # Lost once more, then the same content arrives in other bytes: those take its place.
    blob.unlink()
    other = _repacked(data)
    assert other != data
    third = upload(client, token, other)
    assert third.status_code == 200 and third.json()["id"] == episode_id, third.text
    assert client.get(f"/api/v1/episodes/{episode_id}/archive", headers=ctl).content == other
    # With the blob in place, other bytes of the same content change nothing.
    assert upload(client, token, data).status_code == 200
    assert client.get(f"/api/v1/episodes/{episode_id}/archive", headers=ctl).content == other
    assert list(Path(client.app.state.store.incoming).iterdir()) == []  # type: ignore[attr-defined]


def test_a_method_a_route_does_not_take_is_405_with_the_methods_it_does(
        client: TestClient, tokens: dict[Role, str]) -> None:
    """The console's catch-all file mount used to answer these 404."""
    by_path: dict[str, set[str]] = {}
    for method, path in MATRIX:
        by_path.setdefault(path, set()).add(method)
    checked = 0
    for path, methods in by_path.items():
        # GET /jobs/claim is GET /jobs/{job_id} for a job named "claim": 404, rightly.
        if "GET" in methods or path.endswith("/events") or path == "/api/v1/jobs/claim":
            continue
        url = path.replace("{", "").replace("}", "")  # any id: the method is refused first
        response = client.get(url, headers=auth(tokens[Role.ADMIN]))
        assert response.status_code == 405, (path, response.status_code)
        assert set(response.headers["allow"].split(", ")) >= methods - {"HEAD"}, path
        checked += 1
    assert checked >= 10
    assert client.get("/api/v1/no-such-route").status_code == 404
    page = client.get("/")
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert client.get("/js/api.js").status_code == 200


def test_a_boolean_is_not_a_number(client: TestClient, tokens: dict[Role, str],
                                   session_id: str) -> None:
    """Lax validation took true and false for 1 and 0 in numeric fields."""
    op, ctl = auth(tokens[Role.OPERATOR]), auth(tokens[Role.CONTROL])
    cases = [
        ("/api/v1/sessions", op, {"name": "b", "task": "pick",
                                  "stopping_rule": {"min_improvement": False}},
         "min_improvement"),
        ("/api/v1/sessions", op, {"name": "b", "task": "pick",
                                  "stopping_rule": {"intervention_rounds": True}},
         "intervention_rounds"),
        ("/api/v1/jobs", op, {"kind": "from_scratch", "session_id": session_id,
                              "priority": True}, "priority"),
    ]
    robot = client.post("/api/v1/robots", headers=ctl,
                        json={"name": "bool-robot", "backend": "sim"}).json()
    cases.append((f"/api/v1/robots/{robot['id']}/heartbeat", ctl,
                  {"mode": "idle", "in_control": "none", "loop_hz": False}, "loop_hz"))
    for url, headers, body, field in cases:
        response = client.post(url, headers=headers, json=body)
        assert response.status_code == 422, (url, response.text)
        assert field in response.text
    # Numbers still pass, an integer for a float included.
    ok = client.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl,
                     json={"mode": "idle", "in_control": "none", "loop_hz": 500})
    assert ok.status_code == 200, ok.text


def test_a_number_or_text_is_not_a_boolean(client: TestClient, tokens: dict[Role, str],
                                           session_id: str, tmp_path: Path) -> None:
    """Lax validation took 1, 0 and "yes" for true and false: a label is what the person
    said, and a worker's ``retryable`` decides whether a job runs again."""
    op = auth(tokens[Role.OPERATOR])
    ep = upload(client, tokens[Role.CONTROL], episode_archive(tmp_path, session_id)).json()
    url = f"/api/v1/episodes/{ep['id']}/labels"
    before = client.get(f"/api/v1/episodes/{ep['id']}", headers=op).json()
    for body, field in (({"success": 1}, "success"), ({"discarded": "yes"}, "discarded"),
                        ({"subtasks": {"grasp": 0}}, "grasp")):
        response = client.patch(url, headers=op, json=body)
        assert response.status_code == 422, (body, response.text)
        assert field in response.text
    assert client.get(f"/api/v1/episodes/{ep['id']}", headers=op).json() == before
    labelled = client.patch(url, headers=op, json={"success": False,
                                                   "subtasks": {"grasp": None}})
    assert labelled.status_code == 200 and labelled.json()["success"] is False
    job = client.post("/api/v1/jobs", headers=op, json={"kind": "from_scratch",
                                                        "session_id": session_id}).json()
    wrk = auth(tokens[Role.WORKER])
    claimed = client.post("/api/v1/jobs/claim", headers=wrk, json={"worker": "w"}).json()
    assert claimed["id"] == job["id"]
    refused = client.post(f"/api/v1/jobs/{job['id']}/fail", headers=wrk, json={
        "lease": claimed["lease"], "error": "x", "retryable": 0})
    assert refused.status_code == 422 and "retryable" in refused.text
    assert client.get(f"/api/v1/jobs/{job['id']}", headers=op).json()["status"] == "running"


def test_an_upload_declared_as_another_content_type_is_415_and_stores_nothing(
        client: TestClient, tokens: dict[Role, str]) -> None:
    ctl, wrk = auth(tokens[Role.CONTROL]), auth(tokens[Role.WORKER])
    blob = b"checkpoint bytes " * 64
    sha = hashlib.sha256(blob).hexdigest()
    for url, headers in ((f"/api/v1/artifacts/{sha}", wrk), ("/api/v1/episodes", ctl)):
        method = "PUT" if "artifacts" in url else "POST"
        for wrong in ("application/json", "multipart/form-data; boundary=x",
                      "application/x-www-form-urlencoded"):
            response = client.request(method, url, content=blob,
                                      headers={**headers, "Content-Type": wrong})
            assert response.status_code == 415, (url, wrong, response.text)
            assert wrong.split(";")[0] in response.json()["detail"]
    assert client.get(f"/api/v1/artifacts/{sha}", headers=wrk).status_code == 404
    assert list(Path(client.app.state.store.incoming).iterdir()) == []  # type: ignore[attr-defined]
    # The declared types, with parameters, still go through.
    put = client.put(f"/api/v1/artifacts/{sha}", content=blob,
                     headers={**wrk, "Content-Type": "Application/Octet-Stream; x=1"})
    assert put.status_code == 201, put.text


def test_an_operator_gets_a_short_login_for_a_robots_3d_view(client: TestClient,
                                                             tokens: dict[Role, str]) -> None:
    """The robot's key goes to its control process alone; an operator's console gets a
    token signed with it, naming the operator, that the control process checks offline."""
    import time

    from contract.view_token import ViewTokenError, verify

    robot = client.post("/api/v1/robots", headers=auth(tokens[Role.CONTROL]), json={
        "name": "view-robot", "backend": "sim", "task": "pick"}).json()
    key = robot["view_key"]
    again = client.post("/api/v1/robots", headers=auth(tokens[Role.CONTROL]), json={
        "name": "view-robot", "backend": "sim", "task": "pick"}).json()
    assert again["view_key"] == key  # a restart keeps the logins the console holds
    for read in (client.get(f"/api/v1/robots/{robot['id']}", headers=auth(tokens[Role.VIEWER])),
                 client.get("/api/v1/robots", headers=auth(tokens[Role.VIEWER]))):
        assert read.status_code == 200 and "view_key" not in read.text
    url = f"/api/v1/robots/{robot['id']}/view-token"
    assert client.post(url, headers=auth(tokens[Role.VIEWER])).status_code == 403
    grant = client.post(url, headers=auth(tokens[Role.OPERATOR]))
    assert grant.status_code == 200, grant.text
    body = grant.json()
    checked = verify(key, robot["id"], body["token"], now=time.time())
    assert checked.operator == body["operator"] == "operator-person"
    assert 250 < checked.expires_at - time.time() <= 300
    with pytest.raises(ViewTokenError):
        verify(key, "another-robot", body["token"], now=time.time())
    assert client.post(f"/api/v1/robots/{X}/view-token",
                       headers=auth(tokens[Role.OPERATOR])).status_code == 404
