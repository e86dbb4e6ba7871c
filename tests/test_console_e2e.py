"""The console as the lab uses it, end to end in headless Chromium: a real uvicorn server,
a real control process on the simulation (with its Viser view) and a real training worker.
The teaching loop with console buttons only (paper, Algorithm 1): log in, create a session
that trains after each round, run a warm-up round of 3 demonstrations that runs its
episodes one after another and trains by itself, see them appear live and label one with
the keyboard, find the trained policy chosen for the next round, run a DAgger round with it
and see its proposed action move in the embedded 3D view, and its fine-tune follow.
Screenshots of each step are kept with the test's files; no console error is allowed
(tests/conftest.py's page)."""

from __future__ import annotations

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

# The lab's presets file gives the session a tiny network's training, so that each round's
# job takes seconds on a CPU.
PRESETS = """
[e2e]
description = "thirty steps of a tiny network: seconds on a CPU"
finetune_steps = 20
[e2e.params]
steps = 30
batch_size = 8
lr = 3e-3
warmup_steps = 2
val_every = 10
checkpoint_every = 10
val_fraction = 0.5
policy = { down_dims = [16, 32], kernel_size = 3, n_groups = 4, step_embed_dim = 16, \
lowdim_feature_dim = 16 }
"""
WARMUP = 3


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("e2e")
    (root / "presets.toml").write_text(PRESETS)
    settings = Settings(data_dir=root / "server", training_presets=root / "presets.toml")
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
             # Recorded wrist cameras (small: the loop renders them each step), for the
             # episode page's replay.
             "--cameras", "48x64",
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

    # Taken once the frame holds still, which on a loaded machine took past the default
    # 20 s: the bound is a hang's, as the waits above.
    shot = page.locator("#viser").screenshot(timeout=120_000)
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


def _round_progress(stack: dict[str, Any], session_id: str) -> object:
    """What a round that runs itself changes: its robot's episode, its episodes stored, and
    its training job's state."""
    api = stack["api"]
    return (_robot_progress(stack), len(api.get("/episodes", params={"session_id": session_id})
                                        .json()), _job_progress(api))


def _round(api: httpx.Client, session_id: str, index: int) -> dict[str, Any]:
    return dict(api.get(f"/sessions/{session_id}/rounds").json()[index])


def _trained(api: httpx.Client, rnd: dict[str, Any]) -> bool:
    job_id = rnd["training_job_id"]
    return job_id is not None and api.get(f"/jobs/{job_id}").json()["status"] not in (
        "queued", "running")


def test_a_lab_day_in_the_console(page: Page, stack: dict[str, Any], tmp_path: Path) -> None:
    api, url = stack["api"], stack["url"]
    step = iter(range(1, 100))

    def shot(name: str) -> None:
        page.screenshot(path=str(tmp_path / f"{next(step):02d}-{name}.png"), full_page=True)

    page.goto(url + "/")
    page.fill("#token", stack["tokens"][Role.OPERATOR])
    page.click("#login button[type=submit]")
    expect(page.locator("#live")).to_have_text("live")

    # A session that trains after each round, from the lab's preset.
    page.fill("#new-session-name", "e2e teaching")
    expect(page.locator("#new-session-task")).to_have_value(TASK)  # what the robot runs
    page.select_option("#new-session-preset", "e2e")
    page.select_option("#new-session-method", "continual")
    shot("new-session")
    page.click("#create-session button[type=submit]")
    expect(page.locator("h1")).to_have_text("e2e teaching")
    session_id = page.evaluate("location.hash").rsplit("/", 1)[-1]
    # The operator's 3D view opens with a login, its websocket at /login/<token>.
    _view_loaded(page)
    expect(page.locator("#viser")).to_be_visible()
    expect(page.locator("#viser-login")).to_contain_text("Logged in to the 3D view as")
    assert "%2Flogin%2Frcv1." in (page.locator("#viser").get_attribute("src") or "")
    expect(page.locator("#rounds")).to_contain_text("No rounds yet")
    # No policy yet, so no DAgger round: the warm-up comes first.
    expect(page.locator("#round-policy")).to_have_value("")
    expect(page.locator("#start-dagger")).to_be_disabled()

    # A warm-up of 3 demonstrations: one Start, and the round runs them one after another.
    page.fill("#round-episodes", str(WARMUP))
    page.click("#start-warmup")
    expect(page.locator("#rounds .round.open .round-progress")).to_contain_text(
        f"of {WARMUP} episodes", timeout=20_000)
    rows = page.locator("#episodes-table tbody tr[data-id]")
    # As long as the robot records, a slow machine is only slow (a seed may run beside).
    wait_while_moving(lambda: rows.count() >= 1, lambda: _round_progress(stack, session_id),
                      "the warm-up's first episode")
    # What the policy will see: the wrist cameras, live in the robot panel.
    cameras = page.locator("#robot-cameras img")
    expect(cameras).to_have_count(2)
    page.wait_for_function("() => [...document.querySelectorAll('#robot-cameras img')]"
                           ".every((i) => i.complete && i.naturalWidth > 0)", timeout=60_000)
    shot("warmup-running")
    wait_while_moving(lambda: rows.count() >= WARMUP,
                      lambda: _round_progress(stack, session_id), "the warm-up's episodes")
    expect(rows).to_have_count(WARMUP)  # live, over SSE
    expect(page.locator("#rounds .round.closed .round-progress")).to_have_text(
        f"{WARMUP} of {WARMUP} episodes")
    expect(page.locator("#statistics")).to_contain_text(f"{WARMUP} episodes")
    # The recordings came labelled by the simulated operator's own judgement; the person
    # overrules one from the keyboard.
    expect(rows.nth(0).locator(".label-cell")).to_have_text("success")
    page.keyboard.press("f")
    expect(rows.nth(0).locator(".label-cell")).to_have_text("failure")
    demos = api.get("/episodes", params={"session_id": session_id}).json()
    successes = sum(1 for e in demos if e["success"])
    expect(page.locator("#statistics")).to_contain_text(
        f"success {100 * successes / WARMUP:.0f} %")
    labelled = api.get(f"/episodes/{rows.nth(0).get_attribute('data-id')}").json()
    assert labelled["success"] is False and labelled["labelled_by"] == "operator-person"

    # The closed round trained by itself, from the preset: behaviour cloning from scratch.
    wait_while_moving(lambda: _trained(api, _round(api, session_id, 0)),
                      lambda: _round_progress(stack, session_id), "the warm-up's training")
    warmup = _round(api, session_id, 0)
    job = api.get(f"/jobs/{warmup['training_job_id']}").json()
    assert (job["kind"], job["status"], job["params"]["steps"]) == ("from_scratch",
                                                                     "succeeded", 30)
    expect(page.locator("#rounds .round.closed")).to_contain_text("trained by job")
    [policy] = api.get("/policies").json()
    assert policy["job_id"] == job["id"] and policy["session_id"] == session_id
    # ...and its policy is the next round's, without a click.
    expect(page.locator("#round-policy")).to_have_value(policy["id"])
    expect(page.locator("#start-dagger")).to_be_enabled()
    shot("warmup-trained")

    # A DAgger round of one episode with that policy: its proposal moves in the 3D view.
    before = _view(page)
    assert not _path_pixels(before).any()  # no policy has proposed anything yet
    page.fill("#round-episodes", "1")
    page.click("#start-dagger")
    expect(page.locator("#rounds .round.open.kind-dagger")).to_have_count(1, timeout=20_000)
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
    shot("dagger-proposal")
    assert _path_pixels(first).sum() >= 50, "no proposed path was drawn"
    assert moved > 20, "the proposed path did not move"
    wait_while_moving(lambda: rows.count() >= WARMUP + 1,
                      lambda: _round_progress(stack, session_id), "the DAgger episode")
    expect(rows).to_have_count(WARMUP + 1)
    stored = api.get("/episodes", params={"session_id": session_id}).json()
    assert {e["policy_id"] for e in stored} == {None, policy["id"]}
    # Every episode, started by the round itself, is under the person who started it.
    assert {e["operator"] for e in stored} == {"operator-person"}
    # The round closed with its one episode, and Continual DAgger fine-tunes its policy.
    expect(page.locator("#rounds .round.closed.kind-dagger")).to_have_count(1)
    dagger = _round(api, session_id, 1)
    finetune = api.get(f"/jobs/{dagger['training_job_id']}").json()
    assert (finetune["kind"], finetune["base_policy_id"], finetune["params"]["steps"]) == (
        "finetune", policy["id"], 20)
    shot("dagger-done")

    # The DAgger episode's page replays what the wrist cameras saw, in step with who drove.
    [dagger_episode] = [e for e in stored if e["policy_id"] == policy["id"]]
    page.goto(f"{url}/#/episodes/{dagger_episode['id']}")
    expect(page.locator("#replay video")).to_have_count(2)
    page.wait_for_function("() => [...document.querySelectorAll('#replay video')]"
                           ".every((v) => v.readyState >= 2 && v.videoWidth === 64)")
    fps = api.get(f"/console/episodes/{dagger_episode['id']}/trace").json()["fps"]
    page.locator("#replay-step").fill("20")
    expect(page.locator("#replay-readout")).to_contain_text(f"step 20 · {20 / fps:.1f} s ·")
    expect(page.locator("#control-timeline line.cursor")).to_have_attribute("visibility",
                                                                            "visible")
    shot("replay")  # and the page fixture fails the test on any console error

    # And in the robot's 3D view: the follower, the leader and the proposal as recorded,
    # under the view's own scrubber, until Back to live.
    _view_loaded(page)
    page.locator("#replay-3d-button").click()
    expect(page.locator("#replay-3d-message")).to_contain_text("Sent to")
    # The page brings the view into sight: a view out of sight is not drawn (the browser
    # pauses an offscreen frame's animation frames, in which the view applies its updates).
    expect(page.locator("#viser")).to_be_in_viewport()
    view = page.frame_locator("#viser")
    steps = dagger_episode["num_steps"]
    expect(view.get_by_text(f"step 1 of {steps}")).to_be_visible(timeout=120_000)
    expect(view.get_by_text(dagger_episode["id"])).to_be_visible()
    shot("replay-3d")
    view.get_by_role("button", name="Back to live").click()
    expect(view.get_by_text(f"step 1 of {steps}")).to_have_count(0)
