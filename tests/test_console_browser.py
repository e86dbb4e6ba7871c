"""The browser console end to end: a real uvicorn server on a free loopback port with
SQLite, driven in headless Chromium by Playwright. Logging in, roles, labelling with the
keyboard, statistics, the training queue, live robot status over SSE, and a clean console."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, expect
from services import ServerThread
from srvtest import register_policy
from test_console_api import record_episode

from server import manage
from server.models import Role
from server.settings import Settings

EPISODES = 6


@dataclass
class Console:
    url: str
    tokens: dict[Role, str]
    session_id: str
    robot_id: str
    episode_ids: list[str]

    def api(self, method: str, path: str, role: Role = Role.OPERATOR, **kw: Any) -> Any:
        response = httpx.request(method, f"{self.url}/api/v1{path}", timeout=10,
                                 headers={"Authorization": f"Bearer {self.tokens[role]}"}, **kw)
        response.raise_for_status()
        return response.json() if response.content else None


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    settings = Settings(data_dir=tmp_path_factory.mktemp("data"))
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"t-{role.value}",
                                        operator=f"{role.value}-person") for role in Role}
    with ServerThread(settings) as server:
        c = Console(server.url, tokens, "", "", [])
        c.session_id = c.api("POST", "/sessions", json={"name": "seeded picking", "task": "pick"}
                             )["id"]
        with httpx.Client(base_url=server.url) as http:
            policy = register_policy(http, tokens[Role.WORKER], "seeded-policy", c.session_id)
        round_id = c.api("POST", f"/sessions/{c.session_id}/rounds",
                         json={"kind": "dagger", "policy_id": policy["id"]})["id"]
        root = tmp_path_factory.mktemp("episodes")
        for _ in range(EPISODES):
            c.episode_ids.append(c.api("POST", "/episodes", Role.CONTROL,
                                       content=record_episode(root, c.session_id, round_id))["id"])
        c.robot_id = c.api("POST", "/robots", Role.CONTROL,
                           json={"name": "sim-1", "backend": "sim", "task": "pick"})["id"]
        heartbeat(c, mode="policy", in_control="policy")
        yield c


def heartbeat(c: Console, **state: Any) -> None:
    c.api("POST", f"/robots/{c.robot_id}/heartbeat", Role.CONTROL,
          json={"loop_hz": 500.0, "alerts": [], **state})


def badge_colour(page: Page) -> str:
    return page.locator("#live").evaluate("e => getComputedStyle(e).backgroundColor")


def login(page: Page, console: Console, role: Role) -> None:
    page.goto(console.url + "/")
    expect(page.locator("#live")).to_have_text("offline")
    offline = badge_colour(page)
    page.fill("#token", console.tokens[role])
    page.click("#login button[type=submit]")
    expect(page.locator("#who")).to_contain_text(role.value)
    expect(page.locator("#live")).to_have_text("live")
    # "offline" in the colour of "live" read as all is well (the class was always "live").
    assert badge_colour(page) != offline


def test_viewer_sees_but_cannot_act(page: Page, console: Console) -> None:
    login(page, console, Role.VIEWER)
    expect(page.locator("#sessions")).to_contain_text("seeded picking")
    expect(page.locator("#create-session")).to_be_hidden()
    page.goto(f"{console.url}/#/sessions/{console.session_id}")
    expect(page.locator("#episodes-table tbody tr")).to_have_count(EPISODES)
    expect(page.locator("#robot-mode")).to_have_text("policy")
    for button in ("#cmd-take_over", "#cmd-release", "#cmd-estop", "#start-dagger",
                   "#stop-round", "#start-episode", "#save-episode"):
        expect(page.locator(button)).to_be_hidden()
    page.keyboard.press("s")  # a viewer's shortcut changes nothing
    page.goto(f"{console.url}/#/training")
    expect(page.locator("#enqueue")).to_be_hidden()


def test_operator_teaches_through_the_session_page(page: Page, console: Console,
                                                   tmp_path: Path) -> None:
    login(page, console, Role.OPERATOR)
    # The task is one the robots run, not typed in.
    expect(page.locator("#new-session-task option")).to_have_count(1)
    expect(page.locator("#new-session-task")).to_have_value("pick")
    expect(page.locator("#no-robot-task")).to_be_hidden()
    page.fill("#new-session-name", "fresh session")
    page.click("#create-session button[type=submit]")
    expect(page.locator("h1")).to_have_text("fresh session")
    assert any(s["name"] == "fresh session" and s["task"] == "pick"
               for s in console.api("GET", "/sessions"))

    page.goto(f"{console.url}/#/sessions/{console.session_id}")
    rows = page.locator("#episodes-table tbody tr")
    expect(rows).to_have_count(EPISODES)
    first, second = (rows.nth(i).get_attribute("data-id") for i in range(2))
    page.keyboard.press("s")
    expect(rows.nth(0).locator(".label-cell")).to_have_text("success")
    page.keyboard.press("j")
    page.keyboard.press("f")
    page.keyboard.press("1")
    page.keyboard.press("d")
    expect(rows.nth(1)).to_have_class("selected discarded")
    page.keyboard.press("n")
    page.fill("#notes-text", "dropped the part")
    page.keyboard.press("Enter")
    expect(rows.nth(1).locator(".notes-cell")).to_have_text("dropped the part")
    assert console.api("GET", f"/episodes/{first}")["success"] is True
    labelled = console.api("GET", f"/episodes/{second}")
    assert (labelled["success"], labelled["subtasks"]["grasp"], labelled["discarded"],
            labelled["notes"], labelled["labelled_by"]) == (
        False, True, True, "dropped the part", "operator-person")

    reason = console.api("GET", f"/sessions/{console.session_id}/statistics"
                         )["recommendation"]["reason"]
    expect(page.locator("#recommendation-reason")).to_have_text(reason)
    expect(page.locator("#statistics svg.plot")).to_have_count(3)

    # The copilot asks for help (alerts come as "kind: detail", as the control process sends
    # them): a banner of its own while the policy drives, gone once a person holds it.
    asking = "help: the policy is unsure (doubt 0.210 rad > 0.150)"
    heartbeat(console, mode="policy", in_control="policy", alerts=[asking])
    expect(page.locator("#help-request")).to_be_visible()
    expect(page.locator("#help-request")).to_contain_text("doubt 0.210 rad")
    expect(page.locator("#robot-alerts li.alert-help")).to_have_count(0)  # shown once
    page.screenshot(path=str(tmp_path / "help-request.png"), full_page=True)
    heartbeat(console, mode="teleop", in_control="human",
              alerts=[asking, "take_over: operator grabbed the leader"])
    expect(page.locator("#robot-mode")).to_have_text("teleop")
    expect(page.locator("#robot-in-control")).to_have_text("human")
    expect(page.locator("#help-request")).to_be_hidden()
    expect(page.locator("#robot-alerts li.alert-help")).to_contain_text("asking for help")
    expect(page.locator("#robot-alerts")).to_contain_text("Operator grabbed the leader")
    page.click("#cmd-take_over")
    expect(page.locator("#cmd-take_over")).to_be_enabled()
    page.click("#cmd-mark_correction")  # recovered: the person now corrects
    expect(page.locator("#cmd-mark_correction")).to_be_enabled()
    kinds: list[str] = []
    deadline = time.monotonic() + 30
    while "mark_correction" not in kinds and time.monotonic() < deadline:
        kinds = [c["kind"] for c in console.api("GET", f"/robots/{console.robot_id}/commands")]
    assert kinds[:2] == ["mark_correction", "take_over"], kinds  # newest first
    # Episodes start on the robot under this session (and its open round, if any).
    page.click("#start-episode")
    page.click("#save-episode")
    deadline = time.monotonic() + 10
    commands: list = []
    while time.monotonic() < deadline and {"start_episode", "stop_episode"} - {
            c["kind"] for c in commands}:
        time.sleep(0.1)
        commands = console.api("GET", f"/robots/{console.robot_id}/commands")
    start = next(c for c in commands if c["kind"] == "start_episode")
    assert start["payload"]["session_id"] == console.session_id
    assert any(c["kind"] == "stop_episode" for c in commands)
    expect(page.locator("#no-viser")).to_have_text("No 3D view")
    page.screenshot(path=str(tmp_path / "session.png"), full_page=True)


def test_episode_page_shows_who_drove_when(page: Page, console: Console,
                                           tmp_path: Path) -> None:
    login(page, console, Role.VIEWER)
    page.goto(f"{console.url}/#/episodes/{console.episode_ids[-1]}")
    timeline = page.locator("#control-timeline")
    expect(timeline.locator("rect.source-human")).to_have_count(1)
    expect(timeline.locator("rect.source-policy")).to_have_count(2)
    # The take-over's recovery, then its correction, in a band under who drove.
    expect(timeline.locator("rect.segment-recovery")).to_have_count(1)
    expect(timeline.locator("rect.segment-correction")).to_have_count(1)
    expect(timeline.locator("rect.segment-recovery title")).to_have_text(
        "recovery: steps 10–12 (1.0–1.3 s)")
    expect(page.locator("svg[aria-label^='Disagreement'] path.trace")).to_have_count(1)
    page.screenshot(path=str(tmp_path / "episode.png"), full_page=True)


def test_training_queue_is_live_and_cancellable(page: Page, console: Console,
                                                tmp_path: Path) -> None:
    login(page, console, Role.OPERATOR)
    page.goto(f"{console.url}/#/training")
    # A named preset fills the parameters, a fine-tune's with its shorter step count.
    page.select_option("#job-kind", "finetune")
    page.select_option("#job-preset", "quick")
    expect(page.locator("#job-params")).to_have_value('{"config":"small","steps":300}')
    page.select_option("#job-kind", "from_scratch")
    expect(page.locator("#job-params")).to_have_value('{"config":"small","steps":800}')
    page.click("#enqueue button[type=submit]")
    jobs = page.locator("#jobs tbody tr")
    expect(jobs).to_have_count(1)
    queued = console.api("GET", "/jobs")[0]
    assert (queued["kind"], queued["params"]) == ("from_scratch",
                                                  {"config": "small", "steps": 800})

    running = console.api("POST", "/jobs", json={"kind": "from_scratch"})
    claimed = console.api("POST", "/jobs/claim", Role.WORKER, json={"worker": "w1"})
    assert claimed["id"] == queued["id"]  # oldest first
    page.locator(f"#jobs tr[data-id='{queued['id']}']").click()
    # The curve is what the worker reports as structured points, not parsed from its log
    # (whose lines, "step 1/3000 loss 1.16689", the console's pattern never matched).
    points = [{"step": s, "total": 200, "loss": 1.0 / s, "elapsed_s": s / 2.0,
               "val_loss": 1.5 / s if s % 50 == 0 else None} for s in range(1, 101)]
    console.api("POST", f"/jobs/{queued['id']}/heartbeat", Role.WORKER,
                json={"lease": claimed["lease"], "progress": 0.5, "points": points,
                      "log": "step 100/200 loss 0.01000\n"})
    expect(page.locator(f"#jobs tr[data-id='{queued['id']}']")).to_contain_text("50 %")
    expect(page.locator("#job-detail path.trace")).to_have_count(2)  # loss, validation loss
    # 2 steps/s over the last minute; 100 steps left.
    expect(page.locator("#job-pace")).to_have_text("step 100/200 · 2.00 steps/s · 50 s left")
    expect(page.locator(f"#jobs tr[data-id='{queued['id']}'] .pace")).to_contain_text(
        "50 s left")

    page.locator(f"#jobs tr[data-id='{running['id']}'] button.cancel").click()
    expect(page.locator(f"#jobs tr[data-id='{running['id']}'] .badge")).to_have_text("cancelled")
    assert console.api("GET", f"/jobs/{running['id']}")["status"] == "cancelled"
    page.locator(f"#jobs tr[data-id='{running['id']}'] button.retry").click()
    expect(jobs).to_have_count(3)
    page.screenshot(path=str(tmp_path / "training.png"), full_page=True)


def test_an_episode_for_another_task_is_refused_with_words(
        page: Page, console: Console, expected_console_errors: list[str]) -> None:
    expected_console_errors.append("status of 409 (Conflict)")
    kitchen = console.api("POST", "/sessions", json={"name": "cooking", "task": "kitchen"})
    before = console.api("GET", f"/robots/{console.robot_id}/commands")
    login(page, console, Role.OPERATOR)
    page.goto(f"{console.url}/#/sessions/{kitchen['id']}")
    page.click("#start-episode")
    alert = page.locator("[role=alert]")
    expect(alert).to_contain_text("is for task 'kitchen'")
    expect(alert).to_contain_text("runs 'pick'")
    assert console.api("GET", f"/robots/{console.robot_id}/commands") == before  # nothing sent


def test_a_policy_is_deployed_to_the_robot_from_the_browser(page: Page, console: Console,
                                                             tmp_path: Path) -> None:
    import hashlib

    blob = b"a checkpoint's bytes"
    sha = hashlib.sha256(blob).hexdigest()
    response = httpx.put(f"{console.url}/api/v1/artifacts/{sha}", content=blob, timeout=10,
                         headers={"Authorization": f"Bearer {console.tokens[Role.WORKER]}"})
    assert response.status_code in (200, 201), response.text
    policy = console.api("POST", "/policies", Role.WORKER,
                         json={"name": "pick-deployable", "checkpoint_sha256": sha,
                               "metrics": {"train_loss": 0.02}})
    login(page, console, Role.OPERATOR)
    page.goto(f"{console.url}/#/training")
    row = page.locator("#policies tbody tr", has_text="pick-deployable")
    expect(row).to_have_count(1)
    row.locator("button.deploy").click()
    deadline = time.monotonic() + 10
    sent: list = []
    while not sent and time.monotonic() < deadline:
        sent = [c for c in console.api("GET", f"/robots/{console.robot_id}/commands")
                if c["kind"] == "load_policy"]
        time.sleep(0.1)
    assert sent and sent[0]["payload"] == {"policy_id": policy["id"]}
    assert sent[0]["issued_by"] == "operator-person"
    # The session page's robot panel shows what was sent.
    page.goto(f"{console.url}/#/sessions/{console.session_id}")
    expect(page.locator("#deployed-policy")).to_have_text(policy["id"][:8])
    page.screenshot(path=str(tmp_path / "deployed.png"), full_page=True)


def test_a_round_that_runs_itself_is_started_from_the_console(page: Page, console: Console,
                                                              tmp_path: Path) -> None:
    """A session with a training preset, and a warm-up round of 3 episodes started from
    its page: the robot is told to start the first (the next ones follow as each is
    stored, and the round closes and trains by itself: tests/server/test_server_rounds)."""
    login(page, console, Role.OPERATOR)
    expect(page.locator("#new-session-preset option")).to_have_count(4)  # by hand + 3
    page.fill("#new-session-name", "self-running")
    page.select_option("#new-session-preset", "quick")
    page.select_option("#new-session-method", "batched")
    # A simulated robot: the policies may observe the simulator's state, or be taught on
    # the wrist cameras as a real robot's must.
    expect(page.locator("#new-session-obs")).to_have_value("state")
    page.select_option("#new-session-obs", "cameras")
    page.click("#create-session button[type=submit]")
    expect(page.locator("h1")).to_have_text("self-running")
    [made] = [s for s in console.api("GET", "/sessions") if s["name"] == "self-running"]
    assert {k: made["training"][k] for k in ("preset", "method", "auto", "obs")} == {
        "preset": "quick", "method": "batched", "auto": True, "obs": "cameras"}
    assert made["training"]["settings"]["params"] == {"config": "small", "steps": 800}
    page.fill("#round-episodes", "3")
    page.click("#start-warmup")
    expect(page.locator("#rounds .round.open")).to_contain_text("0 of 3 episodes")
    [rnd] = console.api("GET", f"/sessions/{made['id']}/rounds")
    assert (rnd["target_episodes"], rnd["robot_id"]) == (3, console.robot_id)
    starts = [c for c in console.api("GET", f"/robots/{console.robot_id}/commands")
              if c["payload"].get("round_id") == rnd["id"]]
    assert [c["kind"] for c in starts] == ["start_episode"]  # one at a time
    page.screenshot(path=str(tmp_path / "self-running-round.png"), full_page=True)


def test_the_robot_panel_shows_each_camera_live(page: Page, console: Console) -> None:
    import io

    import numpy as np
    from PIL import Image

    def frame(value: int) -> bytes:
        out = io.BytesIO()
        Image.fromarray(np.full((60, 80, 3), value, np.uint8)).save(out, format="JPEG")
        return out.getvalue()

    def send(camera: str, value: int) -> None:
        response = httpx.put(f"{console.url}/api/v1/robots/{console.robot_id}/frames/{camera}",
                             content=frame(value), timeout=10, headers={
                                 "Authorization": f"Bearer {console.tokens[Role.CONTROL]}",
                                 "Content-Type": "image/jpeg"})
        assert response.status_code == 204, response.text

    login(page, console, Role.VIEWER)  # watching is enough to see them
    page.goto(f"{console.url}/#/sessions/{console.session_id}")
    expect(page.locator("#robot-panel")).to_be_visible()
    send("left_wrist", 30)
    send("right_wrist", 220)
    left, right = page.locator("#camera-left_wrist"), page.locator("#camera-right_wrist")
    expect(left).to_be_visible()
    expect(right).to_be_visible()
    shade = ("(img) => { const c = document.createElement('canvas'); c.width = img.naturalWidth;"
             " c.height = img.naturalHeight; const g = c.getContext('2d'); g.drawImage(img, 0, 0);"
             " return g.getImageData(5, 5, 1, 1).data[0]; }")
    page.wait_for_function("() => document.querySelector('#camera-right_wrist').naturalWidth > 0")
    assert abs(right.evaluate(shade) - 220) < 10
    # A new frame replaces the old one in place.
    send("left_wrist", 150)
    page.wait_for_function(f"() => {{ const i = document.querySelector('#camera-left_wrist');"
                           f" return i.naturalWidth > 0 && ({shade})(i) > 120; }}")
    expect(page.locator("#robot-cameras img")).to_have_count(2)


def test_an_episode_replays_its_cameras_in_step_with_who_drove(page: Page, console: Console,
                                                               tmp_path: Path) -> None:
    """Frame i of the recorded video is step i (grey 5·i): the scrubber moves the video,
    the cursor on the timeline and the readout of who drove together."""
    from test_console_api import HUMAN

    archive = record_episode(tmp_path, console.session_id, None,
                             cameras={"left_wrist": (32, 48), "right_wrist": (32, 48)})
    episode = console.api("POST", "/episodes", Role.CONTROL, content=archive)
    login(page, console, Role.VIEWER)
    page.goto(f"{console.url}/#/episodes/{episode['id']}")
    expect(page.locator("#replay video")).to_have_count(2)
    page.wait_for_function("() => [...document.querySelectorAll('#replay video')]"
                           ".every((v) => v.readyState >= 2)")
    grey = ("(v) => { const c = document.createElement('canvas'); c.width = v.videoWidth;"
            " c.height = v.videoHeight; const g = c.getContext('2d'); g.drawImage(v, 0, 0);"
            " return g.getImageData(10, 10, 1, 1).data[0]; }")

    def scrub(step: int) -> None:
        page.locator("#replay-step").fill(str(step))
        page.wait_for_function("() => [...document.querySelectorAll('#replay video')]"
                               ".every((v) => !v.seeking && v.readyState >= 2)")

    human = next(iter(HUMAN)) + 1
    scrub(human)
    expect(page.locator("#replay-readout")).to_have_text(
        f"step {human} · {human / 10:.1f} s · human drove")
    assert abs(page.locator("#video-left_wrist").evaluate(grey) - 5 * human) <= 6
    scrub(30)
    expect(page.locator("#replay-readout")).to_have_text("step 30 · 3.0 s · policy drove")
    for camera in ("left_wrist", "right_wrist"):
        assert abs(page.locator(f"#video-{camera}").evaluate(grey) - 150) <= 6
    cursor = page.locator("#control-timeline line.cursor")
    expect(cursor).to_have_attribute("visibility", "visible")
    runs = page.locator("#control-timeline rect.run")
    # The cursor stands inside the run of steps 16-39 (the policy's, after the take-over).
    x = float(cursor.get_attribute("x1") or "nan")
    last = runs.last
    left = float(last.get_attribute("x") or "nan")
    assert left < x < left + float(last.get_attribute("width") or "nan")


def test_on_a_real_robot_the_operator_confirms_each_reset_from_the_console(
        page: Page, console: Console, tmp_path: Path) -> None:
    real = console.api("POST", "/robots", Role.CONTROL,
                       json={"name": "real-1", "backend": "hardware", "task": "pick"})
    session = console.api("POST", "/sessions", json={"name": "hardware round", "task": "pick"})
    rnd = console.api("POST", f"/sessions/{session['id']}/rounds",
                      json={"kind": "warmup", "episodes": 2, "robot_id": real["id"]})
    login(page, console, Role.OPERATOR)
    page.goto(f"{console.url}/#/sessions/{session['id']}")
    expect(page.locator("#rounds .round.open")).to_have_count(1)
    expect(page.locator("#reset-request")).to_be_hidden()  # its first episode runs
    console.api("POST", "/episodes", Role.CONTROL,
                content=record_episode(tmp_path, session["id"], rnd["id"]))
    banner = page.locator("#reset-request")
    expect(banner).to_contain_text("Reset the scene for episode 2 of 2")  # live, over SSE

    def starts() -> int:
        return sum(1 for c in console.api("GET", f"/robots/{real['id']}/commands")
                   if c["kind"] == "start_episode" and c["payload"]["round_id"] == rnd["id"])

    assert starts() == 1
    page.click("#next-episode")
    expect(banner).to_be_hidden()
    assert starts() == 2
