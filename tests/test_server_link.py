"""The control process and the server over real HTTP: commands from the console drive
episodes, state is reported, and recordings reach the server even when it was down."""

from __future__ import annotations

import io
import json
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from services import ServerThread

from control.link.frames import PREVIEW_SIZE
from control.link.server import REJECTED_MARK, UPLOADED_MARK, LinkConfig, ServerLink
from control.operators.inputs import Button, InputBus
from control.robot import models
from control.session import ControlSession, SimRunConfig
from control.session.recording import recorder_factory
from server.models import Role


def _session_factory(outbox: Path, task: str = "pick"):
    probe = ControlSession(SimRunConfig(task=task))
    objects = probe.env.task.objects(probe.env.sim)
    probe.close()
    return recorder_factory(outbox, models.follower(), models.leader(), objects, task=task,
                            session_id="local", operator="simulated", fps=20, cameras={},
                            realtime=False)


def test_console_commands_start_episodes_that_land_on_the_server(stack, tmp_path) -> None:
    op = {"Authorization": f"Bearer {stack['tokens'][Role.OPERATOR]}"}
    outbox = tmp_path / "outbox"
    with ServerThread(stack["settings"], stack["port"]):
        api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
        session_id = api.post("/sessions", json={"name": "link test", "task": "pick"}).json()[
            "id"]
        bus = InputBus()
        link = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-test", "sim", bus,
                          outbox, LinkConfig(heartbeat_period=0.05, poll_period=0.05))
        session = ControlSession(SimRunConfig(task="pick", seed=1), None, _session_factory(outbox),
                             bus)
        link.start()
        try:
            for _ in range(100):
                if link.robot_id is not None:
                    break
                time.sleep(0.05)
            assert link.robot_id is not None
            robot = api.get(f"/robots/{link.robot_id}").json()
            assert robot["name"] == "sim-test"
            # A double click on Start: one episode, not two.
            for _ in range(2):
                api.post(f"/robots/{link.robot_id}/commands",
                         json={"kind": "start_episode", "payload": {"session_id": session_id}})
            stop = threading.Event()
            runs: list = []
            worker = threading.Thread(target=lambda: runs.extend(session.serve(link, stop)))
            worker.start()
            deadline = time.monotonic() + 30
            while session.env.sim.time < 0.5 and time.monotonic() < deadline:
                time.sleep(0.05)  # the command was taken and its episode is running
            while link.starts.empty() and time.monotonic() < deadline:
                time.sleep(0.05)  # the second start came during the episode
            # Held open until the episode is over: a queued start would run right after it.
            while not runs and worker.is_alive() and session.episode_id is not None:
                time.sleep(0.05)
            time.sleep(0.5)
            stop.set()
            worker.join(timeout=60)
            assert len(runs) == 1 and runs[0].saved is not None
            link.close(drain_seconds=20)
        finally:
            session.close()
        episodes = api.get("/episodes", params={"session_id": session_id}).json()
        assert len(episodes) == 1
        assert episodes[0]["operator"] == "operator-person"  # who pressed start
        assert episodes[0]["num_steps"] == runs[0].steps
        state = api.get(f"/robots/{link.robot_id}").json()["state"]
        assert state["mode"] in ("idle", "teleop")
        assert any(a.startswith("refused: start_episode ignored: it came while an episode")
                   for a in state["alerts"]), state
        assert (Path(runs[0].saved) / UPLOADED_MARK).exists()
        # The wrist cameras went live to the console while it ran (none were recorded, so
        # at the preview size), and the server holds only the latest of each.
        frames = api.get(f"/robots/{link.robot_id}/frames").json()
        assert {f["camera"] for f in frames} == {c.name for c in models.follower().cameras}
        assert all(f["seq"] >= 1 for f in frames), frames
        image = Image.open(io.BytesIO(api.get(
            f"/robots/{link.robot_id}/frames/{frames[0]['camera']}").content))
        assert (image.format, image.size) == ("JPEG", PREVIEW_SIZE[::-1])
        assert np.asarray(image).std() > 5  # a rendered scene, not a blank


def test_a_server_that_was_down_still_gets_every_episode_once(stack, tmp_path) -> None:
    outbox = tmp_path / "outbox"
    op = {"Authorization": f"Bearer {stack['tokens'][Role.OPERATOR]}"}
    # Two episodes recorded while no server is listening.
    with ServerThread(stack["settings"], stack["port"]):
        api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
        session_id = api.post("/sessions", json={"name": "offline", "task": "pick"}).json()[
            "id"]
    link = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-off", "sim",
                      InputBus(), outbox, LinkConfig(retry_min=0.05, retry_max=0.2))
    link.start()
    factory = _session_factory(outbox)
    session = ControlSession(SimRunConfig(task="pick", episodes=2, seed=1), None,
                         lambda seed, info: factory(seed, {**info, "session_id": session_id}))
    session.on_saved = link.submit_episode
    runs = session.run()
    session.close()
    time.sleep(0.5)
    assert not link.connected and link.uploaded == []
    link.close()
    assert all(r.saved for r in runs)
    # The server comes back; a new control process finds the outbox and uploads it all.
    with ServerThread(stack["settings"], stack["port"]):
        again = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-off", "sim",
                           InputBus(), outbox, LinkConfig(poll_period=0.05))
        again.start()
        deadline = time.monotonic() + 30
        while len(again.uploaded) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        again.close()
        api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
        stored = api.get("/episodes", params={"session_id": session_id}).json()
        assert sorted(e["num_steps"] for e in stored) == sorted(r.steps for r in runs)
        # Uploading again stores nothing twice.
        third = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-off", "sim",
                           InputBus(), outbox)
        for run in runs:
            (Path(run.saved or "") / UPLOADED_MARK).unlink()
        third.start()
        deadline = time.monotonic() + 30
        while len(third.uploaded) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        third.close()
        assert len(api.get("/episodes", params={"session_id": session_id}).json()) == 2


def test_console_take_over_reaches_the_input_bus(stack, tmp_path) -> None:
    op = {"Authorization": f"Bearer {stack['tokens'][Role.OPERATOR]}"}
    bus = InputBus()
    with ServerThread(stack["settings"], stack["port"]):
        link = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-bus", "sim", bus,
                          tmp_path / "outbox", LinkConfig(poll_period=0.05))
        link.start()
        for _ in range(100):
            if link.robot_id is not None:
                break
            time.sleep(0.05)
        api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
        kinds = ("take_over", "mark_correction", "release", "estop")
        for kind in kinds:
            assert api.post(f"/robots/{link.robot_id}/commands",
                            json={"kind": kind}).status_code == 201
        deadline = time.monotonic() + 60
        events: list = []
        while len(events) < len(kinds) and time.monotonic() < deadline:
            events += bus.drain()
            time.sleep(0.05)
        link.close()
    assert [e.button for e in events] == [Button.TAKE_OVER, Button.MARK_CORRECTION,
                                          Button.RELEASE, Button.ESTOP]
    assert {e.source for e in events} == {"server"}
    assert {e.operator for e in events} == {"operator-person"}


@pytest.mark.parametrize("operator", ["server", "simulated"])
def test_losing_the_server_mid_episode_stops_a_console_driven_robot(stack, tmp_path,
                                                                     operator: str) -> None:
    """With the console as the only way to stop it, the robot goes to SAFE when the server
    goes away; with a person (here the simulated one) at the leader it is only reported.
    Either way the episode is recorded."""
    from control.policy.scripted import ExpertPolicy
    from control.tasks import make_task

    op = {"Authorization": f"Bearer {stack['tokens'][Role.OPERATOR]}"}
    outbox = tmp_path / "outbox"
    bus = InputBus()
    link = ServerLink(stack["url"], stack["tokens"][Role.CONTROL], "sim-comms", "sim", bus,
                      outbox, LinkConfig(poll_period=0.05, retry_min=0.05, retry_max=0.2,
                                         comms_timeout=1.0))
    policy = ExpertPolicy(make_task("pick"), models.follower())
    session = ControlSession(SimRunConfig(task="pick", seed=1, operator=operator, realtime=True,
                                      episode_seconds=6.0),
                         policy, _session_factory(outbox), bus)
    stop = threading.Event()
    runs: list = []
    worker = threading.Thread(target=lambda: runs.extend(session.serve(link, stop)))
    try:
        with ServerThread(stack["settings"], stack["port"]):
            api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
            session_id = api.post("/sessions", json={"name": "comms", "task": "pick"}
                                  ).json()["id"]
            link.start()
            deadline = time.monotonic() + 120  # hang guards: each wait ends on its event
            while link.robot_id is None and time.monotonic() < deadline:
                time.sleep(0.05)
            api.post(f"/robots/{link.robot_id}/commands",
                     json={"kind": "start_episode", "payload": {"session_id": session_id}})
            worker.start()
            while link.status.mode not in ("policy", "teleop") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert link.status.mode in ("policy", "teleop")
        # The server is gone; the episode goes on being recorded.
        deadline = time.monotonic() + 120
        while not any("comms" in a for a in link.status.alerts) and \
                time.monotonic() < deadline:
            time.sleep(0.05)
        alerts, mode = link.status.alerts, link.status.mode
        stop.set()
        worker.join(timeout=60)
    finally:
        link.close()
        session.close()
    if operator == "server":
        assert mode == "safe", (mode, alerts)
        assert any("comms" in a and "can no longer take over" in a for a in alerts), alerts
    else:
        assert mode in ("policy", "teleop"), (mode, alerts)
        assert any(a.startswith("comms:") and "uploads wait" in a for a in alerts), alerts
    assert runs and runs[0].saved is not None and Path(runs[0].saved).is_dir()


def test_a_server_that_forgot_the_robot_gets_it_registered_again(tmp_path) -> None:
    """A 4xx on the state link (here a 404: the server's database was replaced and this
    robot id is unknown) must not end the link thread: it registers anew and goes on."""
    registered: list[str] = []
    forgotten = {"r1"}

    def server(request: httpx.Request) -> httpx.Response:
        path = request.url.path.removeprefix("/api/v1")
        if path == "/robots" and request.method == "POST":
            registered.append(f"r{len(registered) + 1}")
            return httpx.Response(201, json={"id": registered[-1]})
        robot = path.split("/")[2]
        if robot in forgotten:
            return httpx.Response(404, json={"detail": f"robot {robot} not found"})
        if path.endswith("/commands/next"):
            return httpx.Response(200, json=[{"kind": "estop", "payload": {}}])
        return httpx.Response(404)

    bus = InputBus()
    link = ServerLink("http://robocopilot.test", "token", "forgotten", "sim", bus,
                      tmp_path / "outbox", LinkConfig(poll_period=0.01, retry_min=0.01),
                      transport=httpx.MockTransport(server))
    link.start()
    try:
        deadline = time.monotonic() + 10
        while not bus.drain() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert registered[:2] == ["r1", "r2"] and link.robot_id == "r2"
        assert link.connected and "404" in link.last_error
    finally:
        link.close()


def test_the_state_report_rides_on_a_command_poll_at_the_heartbeat_rate(tmp_path) -> None:
    """One request per poll: a heartbeat's report in the body of every poll that falls due
    for one, none sent on its own (a fleet's server takes half the requests)."""
    polls: list[dict | None] = []

    def server(request: httpx.Request) -> httpx.Response:
        path = request.url.path.removeprefix("/api/v1")
        if path == "/robots":
            return httpx.Response(201, json={"id": "r1"})
        assert path == "/robots/r1/commands/next", f"a request of its own: {path}"
        polls.append(json.loads(request.content) if request.content else None)
        return httpx.Response(200, json=[])

    link = ServerLink("http://robocopilot.test", "token", "one-trip", "sim", InputBus(),
                      tmp_path / "outbox", LinkConfig(heartbeat_period=0.1, poll_period=0.02),
                      transport=httpx.MockTransport(server))
    link.status = replace(link.status, mode="teleop", in_control="human")
    link.start()
    try:
        deadline = time.monotonic() + 30
        while sum(p is not None for p in polls) < 4:
            assert time.monotonic() < deadline, link.last_error
            time.sleep(0.02)
    finally:
        link.close()
    reports = [p for p in polls if p is not None]
    assert polls[0] is not None, "the first poll reports at once"
    assert all(r["mode"] == "teleop" and r["in_control"] == "human" for r in reports)
    # Polls between the reports carry none: the report keeps its own, slower rate.
    assert len(polls) > len(reports)


def test_loading_a_policy_does_not_hold_up_the_link(tmp_path) -> None:
    """A checkpoint download takes seconds; meanwhile heartbeats and commands go on (an
    e-stop from the console lands, and the comms watch sees a server that answers)."""
    polls = iter([[{"kind": "load_policy", "payload": {"policy_id": "p1"}}],
                  [{"kind": "estop", "payload": {}}]])

    def server(request: httpx.Request) -> httpx.Response:
        path = request.url.path.removeprefix("/api/v1")
        if path == "/robots":
            return httpx.Response(201, json={"id": "r1"})
        if path.endswith("/commands/next"):
            return httpx.Response(200, json=next(polls, []))
        return httpx.Response(200, json={})

    loading, loaded = threading.Event(), []

    def slow_load(policy_id: str) -> None:
        loading.set()
        time.sleep(1.5)
        loaded.append(policy_id)

    bus = InputBus()
    link = ServerLink("http://robocopilot.test", "token", "loads", "sim", bus,
                      tmp_path / "outbox", LinkConfig(poll_period=0.02),
                      transport=httpx.MockTransport(server))
    link.on_load_policy = slow_load
    link.start()
    try:
        assert loading.wait(5)
        events: list = []
        deadline = time.monotonic() + 1.0
        while not events and time.monotonic() < deadline:
            events = bus.drain()
            time.sleep(0.02)
        assert [e.button for e in events] == [Button.ESTOP] and not loaded
        assert link.unreachable_for() < 0.5
        deadline = time.monotonic() + 5
        while not loaded and time.monotonic() < deadline:
            time.sleep(0.05)
        assert loaded == ["p1"]
    finally:
        link.close()


def test_a_policy_asked_for_twice_at_once_is_downloaded_once_and_both_get_it(tmp_path
                                                                           ) -> None:
    """A start command naming the policy a load command is still fetching (the round's
    first episode, as the autopilot starts it) waited on nothing: both downloads wrote the
    same partial file, and the second found it renamed away."""
    import hashlib

    blob = b"checkpoint " * 50_000
    sha = hashlib.sha256(blob).hexdigest()
    downloads: list[float] = []

    def server(request: httpx.Request) -> httpx.Response:
        path = request.url.path.removeprefix("/api/v1")
        if path == "/policies/p1":
            return httpx.Response(200, json={"id": "p1", "checkpoint_sha256": sha})
        if path == f"/artifacts/{sha}":
            downloads.append(time.monotonic())
            time.sleep(0.3)  # a download in flight when the second request comes
            return httpx.Response(200, content=blob)
        return httpx.Response(404, json={"detail": "no"})

    link = ServerLink("http://robocopilot.test", "token", "loads", "sim", InputBus(),
                      tmp_path / "outbox", transport=httpx.MockTransport(server))
    got: list[Path | BaseException] = []

    def fetch() -> None:
        try:
            got.append(link.download_policy("p1", tmp_path / "policies"))
        except BaseException as exc:
            got.append(exc)

    threads = [threading.Thread(target=fetch) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert len(got) == 2 and all(isinstance(g, Path) for g in got), got
    assert got[0] == got[1] and got[0].read_bytes() == blob  # type: ignore[union-attr]
    assert len(downloads) == 1  # the second waited and took the first one's file
    assert sorted(p.name for p in (tmp_path / "policies").iterdir()) == [f"{sha}.ckpt"]
    link.close()


@pytest.mark.parametrize(("answers", "mark"), [
    ([429, 201], UPLOADED_MARK),  # the login limiter: tried again, then stored
    ([401, 201], UPLOADED_MARK),  # a token being fixed
    ([422], REJECTED_MARK),  # an archive the server cannot take: kept, marked, not retried
    ([409], REJECTED_MARK),  # its id stored with other content
])
def test_an_upload_refused_for_a_while_is_retried_and_one_refused_for_good_is_kept(
        tmp_path, answers: list[int], mark: str) -> None:
    episode = tmp_path / "outbox" / "ep-1"
    episode.mkdir(parents=True)
    (episode / "episode.json").write_text("{}")
    left = list(answers)
    told: list[list[str]] = []  # the alerts of each heartbeat

    def server(request: httpx.Request) -> httpx.Response:
        path = request.url.path.removeprefix("/api/v1")
        if path == "/robots":
            return httpx.Response(201, json={"id": "r1"})
        if path == "/episodes":
            code = left.pop(0) if len(left) > 1 else left[0]
            return httpx.Response(code, json={"detail": f"answer {code}"})
        if path.endswith("/commands/next") and request.content:  # a poll with a report
            told.append(json.loads(request.content)["alerts"])
        return httpx.Response(200, json=[] if path.endswith("/next") else {})

    # Retried after longer than a heartbeat: the console hears of the wait.
    link = ServerLink("http://robocopilot.test", "token", "uploads", "sim", InputBus(),
                      tmp_path / "outbox", LinkConfig(heartbeat_period=0.02, poll_period=0.02,
                                                      retry_min=0.2),
                      transport=httpx.MockTransport(server))
    link.start()
    try:
        deadline = time.monotonic() + 10
        while not any((episode / m).exists() for m in (UPLOADED_MARK, REJECTED_MARK)):
            assert time.monotonic() < deadline, link.last_error
            time.sleep(0.02)
        # The console is told: of the retries while they last, of a refusal for good.
        heard = len(told)
        while len(told) < heard + 2 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        link.close()
    assert (episode / mark).exists()
    assert not (episode / ({UPLOADED_MARK, REJECTED_MARK} - {mark}).pop()).exists()
    said = [a for alerts in told for a in alerts]
    if mark == REJECTED_MARK:
        assert any(a.startswith("upload: episode ep-1 refused by the server, kept")
                   and str(answers[0]) in a for a in told[-1]), told[-1]
    else:
        assert any(a.startswith("upload: 1 episode(s) waiting") for a in said), said
        assert not any(a.startswith("upload:") for a in told[-1]), told[-1]  # all landed


def test_the_console_replays_a_stored_episode_in_the_robots_3d_view(stack, tmp_path) -> None:
    """A replay command names a stored episode: the control process fetches it and plays
    it in its view. One recorded elsewhere (no robot joints) is refused with words the
    console shows; the link stays up, and nothing downloaded is left behind."""
    from srvtest import episode_archive

    from control.process import ControlProcessConfig, build_control_process

    op = {"Authorization": f"Bearer {stack['tokens'][Role.OPERATOR]}"}
    ctl = {"Authorization": f"Bearer {stack['tokens'][Role.CONTROL]}"}
    with ServerThread(stack["settings"], stack["port"]):
        api = httpx.Client(base_url=stack["url"] + "/api/v1", headers=op, timeout=10)
        session_id = api.post("/sessions", json={"name": "replays", "task": "pick"}).json()["id"]
        process = build_control_process(ControlProcessConfig(
            task="pick", policy="scripted", operator="none", server=stack["url"],
            token=stack["tokens"][Role.CONTROL], robot_name="sim-replay", viser=0,
            out=tmp_path / "outbox"), episode_seconds=1.0)
        stop = threading.Event()
        runs: list = []
        worker = threading.Thread(target=lambda: process.run(runs.append, stop))
        process.start()
        worker.start()
        try:
            link, view = process.link, process.session.view
            assert link is not None and view is not None
            _wait(lambda: link.robot_id is not None, "the robot to register")
            commands = f"/robots/{link.robot_id}/commands"

            def stored() -> list[dict]:
                return api.get("/episodes", params={"session_id": session_id}).json()

            def alerts() -> list[str]:
                return api.get(f"/robots/{link.robot_id}").json()["state"].get("alerts", [])

            api.post(commands, json={"kind": "start_episode",
                                     "payload": {"session_id": session_id}})
            _wait(lambda: len(stored()) == 1, "the episode to be stored")
            [recorded] = stored()
            tiny = httpx.post(f"{stack['url']}/api/v1/episodes", headers=ctl, timeout=10,
                              content=episode_archive(tmp_path / "tiny", session_id))
            assert tiny.status_code == 201, tiny.text
            api.post(commands, json={"kind": "replay_episode",
                                     "payload": {"episode_id": tiny.json()["id"]}})
            _wait(lambda: any(a.startswith("refused: replay_episode") and
                              "not recorded by a control process" in a for a in alerts()),
                  "the refusal of an episode with no robot joints")
            assert view.replaying is None
            api.post(commands, json={"kind": "replay_episode",
                                     "payload": {"episode_id": recorded["id"]}})
            _wait(lambda: view.replaying is not None, "the replay")
            assert view.replaying.episode_id == recorded["id"]
            assert view.replaying.num_steps == recorded["num_steps"]
            assert "REPLAY" in view.status.content
            assert link.connected
            assert not list((tmp_path / "outbox" / ".replays").iterdir())  # read, then gone
        finally:
            stop.set()
            worker.join(timeout=60)
            process.close()


def _wait(predicate, what: str, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)
