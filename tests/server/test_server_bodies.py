"""Bodies bounded before they are read (server.api.guards.BoundedBodies), on a real uvicorn:
an unauthenticated or oversize request is answered before its body is sent at all, a
chunked body is cut off at the route's cap, and the refusals lose nothing."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator

import httpx
import pytest
from services import ServerThread

from server.models import Role
from server.settings import Settings

JSON_LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def server(settings: Settings) -> Iterator[ServerThread]:
    bounded = settings.model_copy(update={"max_json_bytes": JSON_LIMIT})
    with ServerThread(bounded) as s:
        yield s


def _headers_only(server: ServerThread, method: str, path: str, headers: dict[str, str]
                  ) -> tuple[int, dict[str, object]]:
    """Send a request's head and none of its body; the server's answer to that."""
    head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as conn:
        conn.sendall(f"{method} {path} HTTP/1.1\r\nHost: test\r\n{head}\r\n".encode())
        answer = b""
        while b"\r\n\r\n" not in answer or len(answer.split(b"\r\n\r\n", 1)[1]) < int(
                _header(answer, b"content-length") or 0):
            chunk = conn.recv(65536)
            if not chunk:
                break
            answer += chunk
    status = int(answer.split(b" ", 2)[1])
    return status, json.loads(answer.split(b"\r\n\r\n", 1)[1] or b"{}")


def _header(answer: bytes, name: bytes) -> bytes | None:
    for line in answer.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        key, _, value = line.partition(b":")
        if key.strip().lower() == name:
            return value.strip()
    return None


FIFTY_MIB = str(50 << 20)


@pytest.mark.parametrize("auth", [None, "Bearer rcp_not-a-token"])
def test_an_unauthenticated_body_is_refused_before_a_byte_of_it_is_sent(
        server: ServerThread, auth: str | None) -> None:
    headers = {"Content-Type": "application/json", "Content-Length": FIFTY_MIB}
    if auth:
        headers["Authorization"] = auth
    status, body = _headers_only(server, "POST", "/api/v1/jobs", headers)
    assert status == 401, body
    assert "token" in str(body["detail"])


def test_an_oversize_body_is_refused_by_its_declared_length_before_it_is_sent(
        server: ServerThread, tokens: dict[Role, str]) -> None:
    headers = {"Authorization": f"Bearer {tokens[Role.OPERATOR]}",
               "Content-Type": "application/json", "Content-Length": FIFTY_MIB}
    status, body = _headers_only(server, "POST", "/api/v1/jobs", headers)
    assert status == 413 and f"limit of {JSON_LIMIT} bytes" in str(body["detail"]), body
    # An upload route has the upload cap (2 MB in these settings), not the JSON one.
    headers["Content-Type"] = "application/octet-stream"
    headers["Content-Length"] = str(3_000_000)
    status, body = _headers_only(server, "PUT", "/api/v1/artifacts/" + "a" * 64, headers)
    assert status == 413 and "2000000" in str(body["detail"]), body


def test_a_chunked_body_is_cut_off_at_the_cap_and_nothing_is_kept(
        server: ServerThread, tokens: dict[Role, str]) -> None:
    api = httpx.Client(base_url=server.url + "/api/v1", timeout=60,
                       headers={"Authorization": f"Bearer {tokens[Role.OPERATOR]}"})
    sent = 0

    def endless() -> Iterator[bytes]:
        nonlocal sent
        yield b'{"task": "pick", "name": "'
        while sent < 20 * JSON_LIMIT:  # would go on well past the cap
            sent += 4096
            yield b"x" * 4096
        yield b'"}'

    before = api.get("/sessions").json()
    try:
        answer = api.post("/sessions", content=endless(),
                          headers={"Content-Type": "application/json"})
        status = answer.status_code
    except httpx.HTTPError:  # the server may close the connection while we still send
        status = 413
    assert status == 413
    assert api.get("/sessions").json() == before  # nothing half-made
    # A body under the cap still goes through, on the same server.
    small = api.post("/sessions", json={"task": "pick", "name": "after the flood"})
    assert small.status_code == 201, small.text


def test_health_answers_while_a_huge_unauthenticated_body_hangs_on_a_connection(
        server: ServerThread) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as slow:
        slow.sendall(b"POST /api/v1/jobs HTTP/1.1\r\nHost: test\r\nContent-Type: "
                     b"application/json\r\nContent-Length: " + FIFTY_MIB.encode()
                     + b"\r\n\r\n" + b"[" * 1000)
        assert httpx.get(server.url + "/api/v1/health", timeout=30).status_code == 200
        answer = slow.recv(65536)
        assert b" 401 " in answer.split(b"\r\n", 1)[0]


def test_the_guard_stops_reading_a_streamed_body_at_the_cap() -> None:
    """How much of a body the app behind the guard is given: one message past the cap,
    never the rest (an app that would read it all, as FastAPI reads a JSON body)."""
    import anyio
    from fastapi import HTTPException

    from server.api.guards import BoundedBodies

    pulled, chunk, answered = 0, 4096, []

    async def reader(scope: dict, receive: object, send: object) -> None:
        try:
            while (await receive())["more_body"]:  # type: ignore[operator]
                pass
        except HTTPException as e:
            answered.append(e.status_code)

    async def receive() -> dict:
        nonlocal pulled
        pulled += chunk
        return {"type": "http.request", "body": b"x" * chunk, "more_body": pulled < 50 << 20}

    async def send(message: dict) -> None:
        raise AssertionError("the reader answers nothing")

    async def someone(request: object) -> str:
        return "someone"

    guard = BoundedBodies(reader, prefix="/api/v1/", json_limit=JSON_LIMIT,
                          upload_limit=1 << 30, uploads=(), authenticate=someone)
    scope = {"type": "http", "method": "POST", "path": "/api/v1/jobs", "headers": [],
             "query_string": b""}
    anyio.run(guard, scope, receive, send)
    assert answered == [413]
    assert JSON_LIMIT < pulled <= JSON_LIMIT + chunk


def test_a_database_away_while_the_guard_checks_a_token_is_503_as_anywhere(
        settings: Settings, monkeypatch: pytest.MonkeyPatch) -> None:
    """The guard answers its own errors as the app does: the database restarting gives the
    503 the clients retry on, not a 500 (seen in the PostgreSQL restart test)."""
    from fastapi.testclient import TestClient
    from sqlalchemy.exc import OperationalError

    from server.api import deps
    from server.app import create_app

    async def database_away(request: object) -> None:
        raise OperationalError("SELECT", {}, Exception("the database system is shutting down"))

    monkeypatch.setattr(deps, "authenticate", database_away)
    with TestClient(create_app(settings)) as c:
        answer = c.post("/api/v1/sessions", json={"task": "pick", "name": "x"},
                        headers={"Authorization": "Bearer rcp_whatever"})
    assert answer.status_code == 503 and answer.headers["retry-after"] == "2", answer.text
