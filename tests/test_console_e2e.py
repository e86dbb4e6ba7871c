"""The console as the lab uses it, end to end in headless Chromium: a real uvicorn server,
a real control process on the simulation (with its Viser view) and a real training worker.
Log in, create a session, run a warm-up round with the simulated operator and see its
episode appear live, label it with the keyboard, see the statistics update, enqueue a
training job and watch it finish, deploy the policy, run a DAgger episode with it and see
the policy's proposed action move in the embedded 3D view."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from playwright.sync_api import Page, expect
from services import ServerThread, free_port, tree_size, wait_while_moving

from server import manage
from server.models import Role
from server.settings import Settings

pytestmark = pytest.mark.slow

TASK = "transport"

# A tiny network, so that the worker's job takes seconds on a CPU.
JOB_PARAMS = {"steps": 30, "batch_size": 8, "lr": 3e-3, "warmup_steps": 2, "val_every": 10,
              "checkpoint_every": 10, "val_fraction": 0.5,
              "policy": {"down_dims": [16, 32], "kernel_size": 3, "n_groups": 4,
                         "step_embed_dim": 16, "lowdim_feature_dim": 16}}


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("e2e")
    settings = Settings(data_dir=root / "server")
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"t-{role.value}",
                                        operator=f"{role.value}-person")
              for role in (Role.OPERATOR, Role.CONTROL, Role.WORKER)}
    viser_port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with ServerThread(settings) as server:
        logs = [(root / "control.log").open("wb"), (root / "worker.log").open("wb")]
        control = subprocess.Popen(
            # `transport`: its demonstration takes 11 s, `pick`'s under 4 s, which was too
            # short a DAgger episode to watch the proposal move on a loaded machine.
            [sys.executable, "-m", "robocopilot.cli", "control", "--task", TASK,
             "--operator", "simulated", "--realtime", "--server", server.url,
             # A tolerant simulated person, who lets the test's barely trained policy
             # drive until it has done nothing for 8 s (or until its jerks read as a grab
             # on the leader) rather than step in at its first disagreement.
             "--operator-epsilon", "10", "--operator-patience", "8",
             "--robot-name", "sim-e2e", "--out", str(root / "outbox"),
             "--viser", str(viser_port)],
            env={**env, "ROBOCOPILOT_CONTROL_TOKEN": tokens[Role.CONTROL]},
            stdout=logs[0], stderr=subprocess.STDOUT)
        worker = subprocess.Popen(
            [sys.executable, "-m", "robocopilot.cli", "worker", "--server", server.url,
             "--name", "e2e-worker", "--workdir", str(root / "worker"), "--poll", "0.5"],
            env={**env, "ROBOCOPILOT_WORKER_TOKEN": tokens[Role.WORKER]},
            stdout=logs[1], stderr=subprocess.STDOUT)
        api = httpx.Client(base_url=server.url + "/api/v1", timeout=10, headers={
            "Authorization": f"Bearer {tokens[Role.OPERATOR]}"})
        try:
            deadline = time.monotonic() + 90
            while not any(r["state"].get("viser_url") for r in api.get("/robots").json()):
                assert control.poll() is None, (root / "control.log").read_text()
                assert time.monotonic() < deadline, "the control process never reported"
                time.sleep(0.3)
            yield {"url": server.url, "tokens": tokens, "api": api, "root": root}
        finally:
            for proc in (control, worker):
                proc.terminate()
            for proc in (control, worker):
                proc.wait(timeout=60)
            for log in logs:
                log.close()


def _view_loaded(page: Page) -> None:
    """The 3D view opens once the console has its login, and then loads its page: a click
    while that page loads waits for it, which on a loaded machine took past a click's
    timeout. Waiting for it here is waiting on the event, with a hang's bound."""
    expect(page.locator("#viser-login")).to_contain_text("Logged in", timeout=120_000)
    frame = page.locator("#viser").element_handle(timeout=120_000).content_frame()
    assert frame is not None
    frame.wait_for_load_state("load", timeout=120_000)


def _view(page: Page) -> np.ndarray:
    from PIL import Image

    shot = page.locator("#viser").screenshot()
    return np.asarray(Image.open(BytesIO(shot)).convert("RGB")).astype(int)


def _path_pixels(image: np.ndarray) -> np.ndarray:
    """Pixels of the left hand's proposed path, in the 3D scene: the view's GUI panel (right)
    has blue buttons and its axes gizmo (bottom left) a blue axis, so both are cut away."""
    h, w, _ = image.shape
    scene = image[:int(0.8 * h), :int(0.5 * w)]
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    # Blue, as the path is drawn (shaded and anti-aliased); the robot's greys are not.
    return (b > 180) & (b - r > 100) & (b - g > 60)


def _robot_progress(stack: dict[str, Any]) -> object:
    """What an episode changes as it runs: the robot's mode and episode, and the recording
    growing in the control process's outbox."""
    [robot] = stack["api"].get("/robots").json()
    return (robot["state"].get("mode"), robot["state"].get("episode_id"),
            tree_size(stack["root"] / "outbox"))


def _job_progress(api: httpx.Client) -> object:
    jobs = api.get("/jobs").json()
    return [(j["status"], j["progress"], j["attempts"], len(j["log_tail"])) for j in jobs]


def _job_settled(api: httpx.Client) -> bool:
    jobs = api.get("/jobs").json()
    return bool(jobs) and jobs[0]["status"] not in ("queued", "running")


def test_a_lab_day_in_the_console(page: Page, stack: dict[str, Any], tmp_path: Path) -> None:
    api, url = stack["api"], stack["url"]
    page.goto(url + "/")
    page.fill("#token", stack["tokens"][Role.OPERATOR])
    page.click("#login button[type=submit]")
    expect(page.locator("#live")).to_have_text("live")

    # A session, and a warm-up round in which the simulated operator demonstrates.
    page.fill("#new-session-name", "e2e teaching")
    expect(page.locator("#new-session-task")).to_have_value(TASK)  # what the robot runs
    page.click("#create-session button[type=submit]")
    expect(page.locator("h1")).to_have_text("e2e teaching")
    session_id = page.evaluate("location.hash").rsplit("/", 1)[-1]
    # The operator's 3D view opens with a login, its websocket at /login/<token>.
    _view_loaded(page)
    expect(page.locator("#viser")).to_be_visible()
    expect(page.locator("#viser-login")).to_contain_text("Logged in to the 3D view as")
    assert "%2Flogin%2Frcv1." in (page.locator("#viser").get_attribute("src") or "")
    expect(page.locator("#rounds")).to_contain_text("No rounds yet")
    page.click("#start-warmup")
    expect(page.locator("#rounds .round.open")).to_have_count(1, timeout=20_000)
    page.click("#start-episode")
    rows = page.locator("#episodes-table tbody tr[data-id]")
    # As long as the robot records, a slow machine is only slow (a seed may run beside).
    wait_while_moving(lambda: rows.count() >= 1, lambda: _robot_progress(stack),
                      "the warm-up episode")
    expect(rows).to_have_count(1)  # live, over SSE
    expect(page.locator("#statistics")).to_contain_text("1 episodes")
    # The recording came labelled by the simulated operator's own judgement; the person
    # overrules it from the keyboard.
    expect(rows.nth(0).locator(".label-cell")).to_have_text("success")
    expect(page.locator("#statistics")).to_contain_text("success 100 %")
    page.keyboard.press("f")
    expect(rows.nth(0).locator(".label-cell")).to_have_text("failure")
    expect(page.locator("#statistics")).to_contain_text("success 0 %")
    [episode] = api.get("/episodes", params={"session_id": session_id}).json()
    assert episode["success"] is False and episode["labelled_by"] == "operator-person"
    page.click("#stop-round")
    expect(page.locator("#rounds .round.open")).to_have_count(0, timeout=20_000)

    # Training through the queue: enqueue, watch it run to the end, deploy the policy.
    page.goto(f"{url}/#/training")
    page.select_option("#job-kind", "from_scratch")
    page.select_option("#job-session", session_id)
    page.fill("#job-params", json.dumps(JOB_PARAMS))
    page.click("#enqueue button[type=submit]")
    job = page.locator("#jobs tbody tr").first
    wait_while_moving(lambda: _job_settled(api), lambda: _job_progress(api),
                      "the training job")
    expect(job.locator(".badge")).to_have_text("succeeded")
    policy_row = page.locator("#policies tbody tr").first
    expect(policy_row).not_to_contain_text("No policies yet")
    [policy] = api.get("/policies").json()
    policy_row.locator("button.deploy").click()

    # A DAgger round with that policy: its proposal moves in the 3D view.
    page.goto(f"{url}/#/sessions/{session_id}")
    _view_loaded(page)
    page.select_option("#round-policy", policy["id"])
    page.click("#start-dagger")
    expect(page.locator("#rounds .round.open.kind-dagger")).to_have_count(1, timeout=20_000)
    before = _view(page)
    page.screenshot(path=str(tmp_path / "before-dagger.png"), full_page=True)
    assert not _path_pixels(before).any()  # no policy has proposed anything yet
    page.click("#start-episode")
    # The tiny policy is poor, so the simulated operator takes over; the policy goes on
    # proposing either way, and the view draws it.
    shown = page.locator("#robot-mode")  # its text, as the DOM holds it (CSS upper-cases it)
    wait_while_moving(lambda: re.search("policy|teleop", shown.text_content() or "") is not None,
                      lambda: (shown.text_content(), _robot_progress(stack)),
                      "the DAgger episode's start")
    [robot] = api.get("/robots").json()
    running = robot["state"]
    # The panel shows both; the rate is whatever the machine gives (48 Hz was seen beside
    # a training run and two test processes): reported, not judged here.
    assert running["episode_id"] and running["loop_hz"] > 0, running
    # Frames of the view until the drawn proposal has changed, while the episode runs (a
    # loaded machine runs the robot's loop and the view slowly).
    first = _view(page)
    moved = 0
    while api.get("/robots").json()[0]["state"].get("episode_id"):
        page.wait_for_timeout(150)  # a screenshot takes longer than a chunk (0.4 s) here
        frame = _view(page)
        if _path_pixels(first).sum() < 50:
            first = frame  # not drawn yet
            continue
        moved = int((_path_pixels(first) ^ _path_pixels(frame)).sum())
        if moved > 20:
            break
    page.screenshot(path=str(tmp_path / "dagger.png"), full_page=True)
    assert _path_pixels(first).sum() >= 50, "no proposed path was drawn"
    assert moved > 20, "the proposed path did not move"
    wait_while_moving(lambda: rows.count() >= 2, lambda: _robot_progress(stack),
                      "the DAgger episode")
    expect(rows).to_have_count(2)
    stored = api.get("/episodes", params={"session_id": session_id}).json()
    assert {e["policy_id"] for e in stored} == {None, policy["id"]}
