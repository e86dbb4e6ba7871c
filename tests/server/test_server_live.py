"""The robots' live link kept in memory (server.live) and the token cache (server.auth):
state reports answered from memory and written behind them, command polls that read the
database only when a command may wait, tokens looked up once, revocations that hold. On
SQLite and PostgreSQL."""

from __future__ import annotations

import asyncio
import time
from datetime import UTC, datetime, timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select

from server import manage
from server.app import create_app
from server.auth import TokenCache, revoke
from server.db import make_engine, session_factory, writing
from server.events import Broker
from server.live import CommandHints, LiveRobots
from server.models import ApiToken, CommandKind, Robot, RobotCommand, Role
from server.settings import Settings

STATE = {"mode": "policy", "in_control": "policy", "loop_hz": 500.0, "alerts": []}


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _row(settings: Settings, robot_id: str) -> Robot:
    engine = make_engine(settings.sqlalchemy_url)
    try:
        with session_factory(engine)() as session:
            row = session.get(Robot, robot_id)
            assert row is not None
            return row
    finally:
        engine.dispose()


def _until(check: object, what: str, limit: float = 120.0) -> None:
    """Waits for ``check()`` (a hang guard, not a speed check)."""
    deadline = time.monotonic() + limit
    while not check():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.02)


def test_a_report_is_read_back_at_once_and_written_behind_it(
        settings: Settings, tokens: dict[Role, str]) -> None:
    ctl = _auth(tokens[Role.CONTROL])
    with TestClient(create_app(settings)) as c:
        robot = c.post("/api/v1/robots", headers=ctl,
                       json={"name": "live-1", "backend": "sim", "task": "pick"}).json()
        answer = c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl,
                        json={**STATE, "alerts": ["first"]})
        assert answer.status_code == 200, answer.text
        reported = answer.json()
        assert reported["state"]["alerts"] == ["first"] and reported["name"] == "live-1"
        # Readers see memory's copy before the database has it...
        seen = c.get(f"/api/v1/robots/{robot['id']}", headers=ctl).json()
        assert seen["state"]["alerts"] == ["first"]
        assert seen["last_heartbeat_at"] == reported["last_heartbeat_at"]
        listed = {r["id"]: r for r in c.get("/api/v1/robots", headers=ctl).json()}
        assert listed[robot["id"]]["state"]["alerts"] == ["first"]
        # ...and the flusher writes it within its period.
        _until(lambda: _row(settings, robot["id"]).state.get("alerts") == ["first"],
               "the report written to the database")
        c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl,
               json={**STATE, "alerts": ["last"]})
    # The server's shutdown writes the last report.
    assert _row(settings, robot["id"]).state["alerts"] == ["last"]
    with TestClient(create_app(settings)) as c:
        again = c.get(f"/api/v1/robots/{robot['id']}", headers=ctl).json()
        assert again["state"]["alerts"] == ["last"]


def test_reports_for_an_unknown_robot_or_of_a_bad_shape_are_refused(
        client: TestClient, tokens: dict[Role, str]) -> None:
    ctl = _auth(tokens[Role.CONTROL])
    missing = client.post("/api/v1/robots/no-such-robot/heartbeat", headers=ctl, json=STATE)
    assert missing.status_code == 404 and "no-such-robot" in missing.json()["detail"]
    polled = client.post("/api/v1/robots/no-such-robot/commands/next", headers=ctl)
    assert polled.status_code == 404
    robot = client.post("/api/v1/robots", headers=ctl,
                        json={"name": "live-2", "backend": "sim", "task": "pick"}).json()
    bad = client.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl,
                      json={**STATE, "mode": "flying"})
    assert bad.status_code == 422
    viewer = client.post(f"/api/v1/robots/{robot['id']}/heartbeat",
                         headers=_auth(tokens[Role.VIEWER]), json=STATE)
    assert viewer.status_code == 403
    # Nothing of the refused reports was taken.
    assert client.get(f"/api/v1/robots/{robot['id']}", headers=ctl).json()["state"] == {}


def test_a_command_reaches_the_next_poll_at_once_and_is_delivered_once(
        settings: Settings, tokens: dict[Role, str]) -> None:
    ctl, op = _auth(tokens[Role.CONTROL]), _auth(tokens[Role.OPERATOR])
    # Memory alone answers "none" for an hour: a command must arrive by its mark.
    patient = settings.model_copy(update={"command_recheck_seconds": 3600.0})
    with TestClient(create_app(patient)) as c:
        robot = c.post("/api/v1/robots", headers=ctl,
                       json={"name": "live-3", "backend": "sim", "task": "pick"}).json()
        c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl, json=STATE)
        poll = f"/api/v1/robots/{robot['id']}/commands/next"
        assert c.post(poll, headers=ctl).json() == []
        issued = c.post(f"/api/v1/robots/{robot['id']}/commands", headers=op,
                        json={"kind": "take_over", "payload": {}})
        assert issued.status_code == 201, issued.text
        taken = c.post(poll, headers=ctl).json()
        assert [t["id"] for t in taken] == [issued.json()["id"]]
        assert taken[0]["status"] == "delivered"
        assert c.post(poll, headers=ctl).json() == []


def test_a_poll_that_carries_a_report_is_the_heartbeat_too_and_still_takes_commands(
        settings: Settings, tokens: dict[Role, str]) -> None:
    ctl, op = _auth(tokens[Role.CONTROL]), _auth(tokens[Role.OPERATOR])
    with TestClient(create_app(settings)) as c:
        robot = c.post("/api/v1/robots", headers=ctl,
                       json={"name": "live-combined", "backend": "sim", "task": "pick"}).json()
        poll = f"/api/v1/robots/{robot['id']}/commands/next"
        issued = c.post(f"/api/v1/robots/{robot['id']}/commands", headers=op,
                        json={"kind": "take_over", "payload": {}}).json()
        told: list[dict] = []
        c.app.state.broker.listen("robot", lambda out: told.append(out.model_dump()))
        taken = c.post(poll, headers=ctl, json={**STATE, "alerts": ["in the poll"]})
        assert taken.status_code == 200, taken.text
        assert [t["id"] for t in taken.json()] == [issued["id"]]
        # The report was taken as a heartbeat's: read back at once, told to the viewers.
        seen = c.get(f"/api/v1/robots/{robot['id']}", headers=ctl).json()
        assert seen["state"]["alerts"] == ["in the poll"]
        assert seen["last_heartbeat_at"] is not None
        assert [t["state"]["alerts"] for t in told] == [["in the poll"]]
        _until(lambda: _row(settings, robot["id"]).state.get("alerts") == ["in the poll"],
               "the poll's report written to the database")
        # A bad report refuses the whole poll: the command queue is left untouched.
        again = c.post(f"/api/v1/robots/{robot['id']}/commands", headers=op,
                       json={"kind": "take_over", "payload": {}}).json()
        bad = c.post(poll, headers=ctl, json={**STATE, "mode": "flying"})
        assert bad.status_code == 422
        assert [t["id"] for t in c.post(poll, headers=ctl).json()] == [again["id"]]
        # A poll without a body is a poll alone: the last report stands.
        assert c.get(f"/api/v1/robots/{robot['id']}",
                     headers=ctl).json()["state"]["alerts"] == ["in the poll"]
        missing = c.post("/api/v1/robots/no-such-robot/commands/next", headers=ctl,
                         json=STATE)
        assert missing.status_code == 404


def test_a_command_committed_elsewhere_is_found_within_the_recheck_period(
        settings: Settings, tokens: dict[Role, str]) -> None:
    """As by another server process: no mark here, so the poll's periodic look finds it."""
    ctl = _auth(tokens[Role.CONTROL])
    quick = settings.model_copy(update={"command_recheck_seconds": 0.2})
    with TestClient(create_app(quick)) as c:
        robot = c.post("/api/v1/robots", headers=ctl,
                       json={"name": "live-4", "backend": "sim", "task": "pick"}).json()
        c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl, json=STATE)
        poll = f"/api/v1/robots/{robot['id']}/commands/next"
        assert c.post(poll, headers=ctl).json() == []
        engine = make_engine(settings.sqlalchemy_url)
        with writing(session_factory(engine)) as session:
            command = RobotCommand(robot_id=robot["id"], kind=CommandKind.TAKE_OVER,
                                   payload={}, issued_by="another process")
            session.add(command)
            session.commit()
            command_id = command.id
        engine.dispose()
        taken: list[dict] = []

        def delivered() -> bool:
            taken.extend(c.post(poll, headers=ctl).json())
            return bool(taken)

        _until(delivered, "the command committed elsewhere delivered")
        assert [t["id"] for t in taken] == [command_id]


def test_an_older_report_never_overwrites_a_newer_one(settings: Settings) -> None:
    """Two server processes each write what they last saw: the newer report stays."""
    engine = make_engine(settings.sqlalchemy_url)
    factory = session_factory(engine)
    with writing(factory) as session:
        robot = Robot(name="live-5", backend="sim", task="pick")
        session.add(robot)
        session.commit()
        robot_id = robot.id
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    older = LiveRobots(factory, clock=lambda: t0)
    newer = LiveRobots(factory, clock=lambda: t0 + timedelta(seconds=1))
    for live, alerts in ((older, ["older"]), (newer, ["newer"])):
        assert live.load(robot_id)
        live.report(robot_id, {**STATE, "alerts": alerts})
    assert newer.flush() == 1 and older.flush() == 1
    assert older.flush() == 0  # nothing new to write
    with factory() as session:
        row = session.scalar(select(Robot).where(Robot.id == robot_id))
        assert row is not None and row.state["alerts"] == ["newer"]
        assert row.last_heartbeat_at == t0 + timedelta(seconds=1)
    # A read through the older process shows the database's newer report, not its own.
    with factory() as session:
        row = session.get(Robot, robot_id)
        assert row is not None
        seen = older.overlay({"id": robot_id, "state": row.state,
                              "last_heartbeat_at": row.last_heartbeat_at})
        assert seen["state"]["alerts"] == ["newer"]
    assert not older.load("no-such-robot")
    # A report for a robot memory does not hold (a flush may drop one between a route's
    # look and its report) is not taken: the route answers 404 from it.
    assert older.report("no-such-robot", STATE) is None
    engine.dispose()


def test_a_robot_deleted_from_the_database_is_forgotten_and_its_reports_refused(
        settings: Settings, tokens: dict[Role, str]) -> None:
    """A row deleted behind the server (by hand, by another process) is dropped from
    memory by the next flush; the robot's next report gets a 404, not a server error."""
    ctl = _auth(tokens[Role.CONTROL])
    with TestClient(create_app(settings)) as c:
        robot = c.post("/api/v1/robots", headers=ctl,
                       json={"name": "live-6", "backend": "sim", "task": "pick"}).json()
        first = c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl, json=STATE)
        assert first.status_code == 200, first.text
        engine = make_engine(settings.sqlalchemy_url)
        try:
            with writing(session_factory(engine)) as session:
                session.delete(session.get(Robot, robot["id"]))
                session.commit()
        finally:
            engine.dispose()
        live: LiveRobots = c.app.state.live  # type: ignore[attr-defined]
        c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl, json=STATE)
        _until(lambda: not live.known(robot["id"]), "the flush dropping the deleted robot")
        after = c.post(f"/api/v1/robots/{robot['id']}/heartbeat", headers=ctl, json=STATE)
        assert after.status_code == 404 and robot["id"] in after.json()["detail"]
        assert c.get(f"/api/v1/robots/{robot['id']}", headers=ctl).status_code == 404


def test_command_hints_look_when_marked_or_when_the_last_look_is_old() -> None:
    now = [0.0]
    hints = CommandHints(recheck=1.0, clock=lambda: now[0])
    assert hints.must_look("r")  # never looked
    assert not hints.must_look("r")
    hints.issued("r")
    assert hints.must_look("r") and not hints.must_look("r")  # the mark is taken once
    now[0] = 0.99
    assert not hints.must_look("r")
    now[0] = 1.5
    assert hints.must_look("r")
    assert hints.must_look("other")  # robots are apart
    always = CommandHints(recheck=0.0, clock=lambda: now[0])
    assert always.must_look("r") and always.must_look("r")


def test_the_token_cache_forgets_by_time_by_revocation_and_by_size() -> None:
    now = [0.0]
    cache: TokenCache[str] = TokenCache(ttl=5.0, max_entries=4, clock=lambda: now[0])
    cache.put("digest-a", "token-a", "alice")
    assert cache.get("digest-a") == "alice" and cache.get("digest-b") is None
    now[0] = 4.9
    assert cache.get("digest-a") == "alice"
    now[0] = 5.0
    assert cache.get("digest-a") is None  # looked up again after ttl
    cache.put("digest-a", "token-a", "alice")
    cache.forget("token-a")
    assert cache.get("digest-a") is None
    for i in range(10):
        cache.put(f"d{i}", f"t{i}", str(i))
    assert cache.get("d9") == "9" and len(cache._found) <= 4
    off: TokenCache[str] = TokenCache(ttl=0.0)
    off.put("digest-a", "token-a", "alice")
    assert off.get("digest-a") is None


def test_a_revoked_token_is_refused_from_the_next_request_despite_the_cache(
        settings: Settings, tokens: dict[Role, str]) -> None:
    admin = _auth(tokens[Role.ADMIN])
    long_cache = settings.model_copy(update={"token_cache_seconds": 3600.0})
    with TestClient(create_app(long_cache)) as c:
        made = c.post("/api/v1/tokens", headers=admin,
                      json={"role": "control", "name": "cached"}).json()
        assert c.get("/api/v1/whoami", headers=_auth(made["token"])).status_code == 200
        assert c.delete(f"/api/v1/tokens/{made['id']}", headers=admin).status_code == 200
        refused = c.get("/api/v1/whoami", headers=_auth(made["token"]))
        assert refused.status_code == 401
        # The guard's path (a body route) refuses it too.
        body = c.post("/api/v1/robots", headers=_auth(made["token"]),
                      json={"name": "x", "backend": "sim", "task": "pick"})
        assert body.status_code == 401


def test_a_token_revoked_by_another_process_is_refused_once_its_cache_time_is_over(
        settings: Settings) -> None:
    secret = manage.create_token(settings, Role.CONTROL, "revoked elsewhere")
    short = settings.model_copy(update={"token_cache_seconds": 0.2})
    with TestClient(create_app(short)) as c:
        assert c.get("/api/v1/whoami", headers=_auth(secret)).status_code == 200
        token_id = c.get("/api/v1/whoami", headers=_auth(secret)).json()["token_id"]
        engine = make_engine(settings.sqlalchemy_url)  # as another server process does
        with writing(session_factory(engine)) as session:
            token = session.get(ApiToken, token_id)
            assert token is not None
            revoke(token, datetime.now(UTC))
            session.commit()
        engine.dispose()
        _until(lambda: c.get("/api/v1/whoami", headers=_auth(secret)).status_code == 401,
               "the token revoked with the CLI refused")


def test_an_event_is_serialised_once_for_every_subscriber_and_told_to_listeners() -> None:
    heard: list[object] = []

    async def scenario() -> list[str]:
        broker = Broker(queue_size=8, loop=asyncio.get_running_loop())
        broker.listen("command", heard.append)
        streams = [broker.stream(keepalive_s=5) for _ in range(3)]
        for s in streams:
            assert await anext(s) == "retry: 2000\n\n"
        pending = [asyncio.ensure_future(anext(s)) for s in streams]
        await asyncio.sleep(0)
        broker.publish("robot", {"id": "r"}, text='{"id":"r"}')
        frames = [await p for p in pending]
        broker.publish("command", {"robot_id": "r"})
        frames += [await anext(s) for s in streams]
        for s in streams:
            await s.aclose()
        return frames

    frames = asyncio.run(scenario())
    assert frames[:3] == ['event: robot\ndata: {"id":"r"}\n\n'] * 3
    assert all(f is frames[0] for f in frames[:3])  # one string, not one per subscriber
    assert frames[3:] == ['event: command\ndata: {"robot_id":"r"}\n\n'] * 3
    assert heard == [{"robot_id": "r"}]


def test_listeners_hear_commands_even_with_no_console_open() -> None:
    heard: list[object] = []
    broker = Broker(queue_size=1)  # no loop, no subscribers
    broker.listen("command", heard.append)
    broker.publish("command", {"robot_id": "r", "kind": "take_over"})
    assert heard == [{"robot_id": "r", "kind": "take_over"}]
