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
        round_id = c.api("POST", f"/sessions/{c.session_id}/rounds", json={"kind": "dagger"})["id"]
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
    kinds = [c["kind"] for c in console.api("GET", f"/robots/{console.robot_id}/commands")]
    assert "take_over" in kinds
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
    expect(page.locator("svg[aria-label^='Disagreement'] path.trace")).to_have_count(1)
    page.screenshot(path=str(tmp_path / "episode.png"), full_page=True)


def test_training_queue_is_live_and_cancellable(page: Page, console: Console,
                                                tmp_path: Path) -> None:
    login(page, console, Role.OPERATOR)
    page.goto(f"{console.url}/#/training")
    page.select_option("#job-kind", "from_scratch")
    page.fill("#job-params", '{"epochs": 2}')
    page.click("#enqueue button[type=submit]")
    jobs = page.locator("#jobs tbody tr")
    expect(jobs).to_have_count(1)
    queued = console.api("GET", "/jobs")[0]
    assert (queued["kind"], queued["params"]) == ("from_scratch", {"epochs": 2})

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
    page.click("#create-session button[type=submit]")
    expect(page.locator("h1")).to_have_text("self-running")
    [made] = [s for s in console.api("GET", "/sessions") if s["name"] == "self-running"]
    assert made["training"] == {"preset": "quick", "method": "batched", "auto": True}
    page.fill("#round-episodes", "3")
    page.click("#start-warmup")
    expect(page.locator("#rounds .round.open")).to_contain_text("runs 3 episodes")
    [rnd] = console.api("GET", f"/sessions/{made['id']}/rounds")
    assert (rnd["target_episodes"], rnd["robot_id"]) == (3, console.robot_id)
    starts = [c for c in console.api("GET", f"/robots/{console.robot_id}/commands")
              if c["payload"].get("round_id") == rnd["id"]]
    assert [c["kind"] for c in starts] == ["start_episode"]  # one at a time
    page.screenshot(path=str(tmp_path / "self-running-round.png"), full_page=True)
