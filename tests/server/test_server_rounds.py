"""Rounds that run themselves (server.rounds, server.round_driver): a round given its
episodes and a robot starts them one after another, closes when it holds them, and is
followed by the training its session's plan names, from a preset, never raw JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from srvtest import auth, episode_archive, register_robot

from contract.training_presets import PRESETS, PresetError, load_presets, parse_presets
from server.models import JobKind, Role, RoundKind, RoundStatus
from server.rounds import RoundState, Step, TrainingPlan, next_step, training_after
from server.settings import Settings

# -- the rules, pure ---------------------------------------------------------------------


@given(kind=st.sampled_from(RoundKind), status=st.sampled_from(RoundStatus),
       target=st.none() | st.integers(1, 50), kept=st.integers(0, 60),
       robot=st.none() | st.just("robot-1"), resets_itself=st.booleans(),
       opened=st.booleans(), confirmed=st.booleans())
def test_a_round_starts_episodes_only_while_it_lacks_them(
        kind: RoundKind, status: RoundStatus, target: int | None, kept: int,
        robot: str | None, resets_itself: bool, opened: bool, confirmed: bool) -> None:
    step = next_step(RoundState(kind, status, target, kept, robot, resets_itself),
                     opened=opened, reset_confirmed=confirmed)
    if status is RoundStatus.CLOSED or target is None:
        assert step is Step.WAIT  # closed, or run by hand: nothing happens by itself
    elif kept >= target:
        assert step is Step.CLOSE
    elif robot is None:
        assert step is Step.WAIT
    elif resets_itself or opened or confirmed:
        assert step is Step.START_EPISODE
    else:  # a real robot's scene: the operator resets it and says so
        assert step is Step.AWAIT_RESET


def test_what_training_follows_each_kind_of_round() -> None:
    continual = TrainingPlan(method="continual", preset="quick")
    batched = TrainingPlan(method="batched", preset="small")
    quick, small = PRESETS["quick"], PRESETS["small"]
    warmup = training_after(RoundKind.WARMUP, None, continual, quick, "s-round-0")
    assert warmup is not None and warmup.kind is JobKind.FROM_SCRATCH
    assert warmup.params == {"config": "small", "steps": 800, "name": "s-round-0",
                             "obs": "state"}
    finetune = training_after(RoundKind.DAGGER, "p1", continual, quick, "s-round-1")
    assert finetune is not None and (finetune.kind, finetune.base_policy_id) == (
        JobKind.FINETUNE, "p1")
    assert finetune.params["steps"] == quick.finetune_steps
    scratch = training_after(RoundKind.DAGGER, "p1", batched, small, "s-round-1")
    assert scratch is not None and (scratch.kind, scratch.base_policy_id) == (
        JobKind.FROM_SCRATCH, None)
    assert scratch.params == {"config": "small", "name": "s-round-1", "obs": "state"}
    # A session of camera policies trains them from scratch on the wrist cameras; its
    # fine-tunes keep what their policy observes.
    cameras = TrainingPlan(method="continual", preset="quick", obs="cameras")
    first = training_after(RoundKind.WARMUP, None, cameras, quick, "c-round-0")
    assert first is not None and first.params["obs"] == "cameras"
    later = training_after(RoundKind.DAGGER, "p1", cameras, quick, "c-round-1")
    assert later is not None and "obs" not in later.params
    with pytest.raises(ValidationError):
        TrainingPlan(obs="pixels")  # type: ignore[arg-type]
    assert training_after(RoundKind.EVALUATION, "p1", continual, quick, "x") is None
    assert training_after(RoundKind.WARMUP, None, TrainingPlan(auto=False), quick, "x") is None


# -- a lab's presets file ------------------------------------------------------------------

LAB_PRESETS = """
[tiny]
description = "thirty steps of a tiny network: seconds on a CPU"
finetune_steps = 10
[tiny.params]
steps = 30
policy = { down_dims = [16, 32] }

[quick]
description = "the lab's own quick"
[quick.params]
config = "small"
steps = 100
"""


def test_a_labs_presets_join_the_built_in_ones() -> None:
    presets = parse_presets(LAB_PRESETS, "lab.toml")
    assert presets["tiny"].params == {"steps": 30, "policy": {"down_dims": [16, 32]}}
    assert presets["tiny"].job_params(name="j", finetune=True)["steps"] == 10
    assert presets["quick"].finetune_steps is None  # a fine-tune trains as long as training
    assert presets["quick"].job_params(name="j", finetune=True)["steps"] == 100


@pytest.mark.parametrize(("text", "says"), [
    ("[tiny\n", "not TOML"),
    ("tiny = 3", "is a value, not a table"),
    ("[Tiny]\ndescription = 'x'", "a name is 1-64 of a-z"),
    ("[tiny]\nparams = {}", "needs a description"),
    ("[tiny]\ndescription = '  '", "needs a description"),
    ("[tiny]\ndescription = 'x'\nsteps = 3", "unknown keys ['steps']"),
    ("[tiny]\ndescription = 'x'\nparams = 3", "params is a table"),
    ("[tiny]\ndescription = 'x'\nfinetune_steps = 0", "positive integer"),
    ("[tiny]\ndescription = 'x'\nfinetune_steps = true", "positive integer"),
    ("[tiny]\ndescription = 'x'\nfinetune_steps = 2.5", "positive integer"),
])
def test_a_presets_file_that_cannot_be_used_is_said_so(text: str, says: str) -> None:
    with pytest.raises(PresetError, match=r"lab\.toml") as err:
        parse_presets(text, "lab.toml")
    assert says in str(err.value)


def test_the_server_refuses_to_start_on_a_broken_presets_file(tmp_path: Path) -> None:
    (tmp_path / "lab.toml").write_text("[tiny]\nparams = {}\n")
    with pytest.raises(ValueError, match="preset 'tiny': needs a description"):
        Settings(data_dir=tmp_path, training_presets=tmp_path / "lab.toml")
    with pytest.raises(ValueError, match=r"missing\.toml"):
        Settings(data_dir=tmp_path, training_presets=tmp_path / "missing.toml")
    (tmp_path / "good.toml").write_text(LAB_PRESETS)
    assert set(load_presets(tmp_path / "good.toml")) == {*PRESETS, "tiny"}


# -- through the API -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def robot(client: TestClient, tokens: dict[Role, str]) -> dict[str, Any]:
    return register_robot(client, tokens[Role.CONTROL], "rounds-robot")


def _session(client: TestClient, op: dict[str, str], name: str,
             training: dict[str, Any] | None) -> dict[str, Any]:
    made = client.post("/api/v1/sessions", headers=op, json={
        "name": name, "task": "pick", **({"training": training} if training else {})})
    assert made.status_code == 201, made.text
    return dict(made.json())


def _starts(client: TestClient, op: dict[str, str], robot: dict[str, Any], round_id: str
            ) -> list[dict[str, Any]]:
    commands = client.get(f"/api/v1/robots/{robot['id']}/commands", headers=op).json()
    return [c for c in commands if c["kind"] == "start_episode"
            and c["payload"].get("round_id") == round_id]


def test_a_warmup_round_runs_its_episodes_and_trains_from_its_preset(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any],
        tmp_path: Path) -> None:
    op, ctl = auth(tokens[Role.OPERATOR]), tokens[Role.CONTROL]
    session = _session(client, op, "warm-up of 3", {"method": "continual", "preset": "quick"})
    assert session["training"] == {"method": "continual", "preset": "quick", "auto": True,
                                   "obs": "state", "settings": PRESETS["quick"].to_dict()}
    rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op, json={
        "kind": "warmup", "episodes": 3, "robot_id": robot["id"]}).json()
    assert (rnd["target_episodes"], rnd["robot_id"]) == (3, robot["id"])
    assert rnd["created_by"] == "operator-person"
    # One episode at a time: the next is started when the one before is stored.
    for n in range(1, 4):
        starts = _starts(client, op, robot, rnd["id"])
        assert len(starts) == n, starts
        # Each under the person who started the round: the episode's operator.
        assert {s["issued_by"] for s in starts} == {"operator-person"}
        assert starts[0]["payload"] == {"session_id": session["id"], "round_id": rnd["id"],
                                        "policy_id": None}
        data = episode_archive(tmp_path / str(n), session["id"], round_id=rnd["id"])
        stored = client.post("/api/v1/episodes", content=data, headers={
            **auth(ctl), "Content-Type": "application/x-tar"})
        assert stored.status_code == 201, stored.text
        if n == 1:  # a retried upload is no new episode, and starts nothing
            again = client.post("/api/v1/episodes", content=data, headers={
                **auth(ctl), "Content-Type": "application/x-tar"})
            assert again.status_code == 200
    assert len(_starts(client, op, robot, rnd["id"])) == 3  # no fourth
    after = client.get(f"/api/v1/sessions/{session['id']}/rounds", headers=op).json()[0]
    assert after["status"] == "closed" and after["training_job_id"] is not None
    job = client.get(f"/api/v1/jobs/{after['training_job_id']}", headers=op).json()
    assert (job["kind"], job["session_id"], job["base_policy_id"]) == (
        "from_scratch", session["id"], None)
    assert job["params"] == {"config": "small", "steps": 800, "name": "warm-up of 3-round-0",
                             "obs": "state"}
    # Closing it again (the console's button, late) enqueues nothing more.
    client.post(f"/api/v1/rounds/{rnd['id']}/close", headers=op)
    jobs = [j for j in client.get("/api/v1/jobs", headers=op).json()
            if j["session_id"] == session["id"]]
    assert len(jobs) == 1


def test_a_round_closed_by_hand_trains_too_and_a_session_without_a_plan_does_not(
        client: TestClient, tokens: dict[Role, str], tmp_path: Path) -> None:
    op, ctl = auth(tokens[Role.OPERATOR]), tokens[Role.CONTROL]
    for name, training, trains in (("planned", {"preset": "small"}, True),
                                   ("by hand", None, False)):
        session = _session(client, op, name, training)
        rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op,
                          json={"kind": "warmup"}).json()
        closed_empty = client.post(f"/api/v1/rounds/{rnd['id']}/close", headers=op).json()
        assert closed_empty["training_job_id"] is None  # nothing to learn from
        rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op,
                          json={"kind": "warmup"}).json()
        data = episode_archive(tmp_path / name, session["id"], round_id=rnd["id"])
        assert client.post("/api/v1/episodes", content=data, headers={
            **auth(ctl), "Content-Type": "application/x-tar"}).status_code == 201
        assert client.get(f"/api/v1/sessions/{session['id']}/rounds",
                          headers=op).json()[1]["status"] == "open"  # by hand: stays open
        closed = client.post(f"/api/v1/rounds/{rnd['id']}/close", headers=op).json()
        assert (closed["training_job_id"] is not None) is trains, closed


def test_a_round_that_cannot_run_is_refused(client: TestClient, tokens: dict[Role, str],
                                           robot: dict[str, Any]) -> None:
    op = auth(tokens[Role.OPERATOR])
    session = _session(client, op, "refusals", {"preset": "quick"})
    rounds = f"/api/v1/sessions/{session['id']}/rounds"
    no_policy = client.post(rounds, headers=op, json={"kind": "dagger", "episodes": 5,
                                                      "robot_id": robot["id"]})
    assert no_policy.status_code == 422 and "needs the policy" in no_policy.text
    no_robot = client.post(rounds, headers=op, json={"kind": "warmup", "episodes": 5})
    assert no_robot.status_code == 422 and "needs the robot" in no_robot.text
    unknown = client.post(rounds, headers=op, json={"kind": "warmup", "episodes": 5,
                                                    "robot_id": "no-such-robot"})
    assert unknown.status_code == 409
    bad_preset = client.post("/api/v1/sessions", headers=op, json={
        "name": "x", "task": "pick", "training": {"preset": "huge"}})
    assert bad_preset.status_code == 422 and "unknown training preset 'huge'" in bad_preset.text
    hand_run = client.post(rounds, headers=op, json={"kind": "dagger"})
    assert hand_run.status_code == 422 and "needs the policy" in hand_run.text
    # Nothing was started for any of them.
    commands = client.get(f"/api/v1/robots/{robot['id']}/commands", headers=op).json()
    assert not [c for c in commands if c["payload"].get("session_id") == session["id"]]


def test_a_round_for_another_task_than_the_robots_is_refused(
        client: TestClient, tokens: dict[Role, str], robot: dict[str, Any]) -> None:
    op = auth(tokens[Role.OPERATOR])
    made = client.post("/api/v1/sessions", headers=op, json={"name": "cooking",
                                                             "task": "kitchen"}).json()
    refused = client.post(f"/api/v1/sessions/{made['id']}/rounds", headers=op, json={
        "kind": "warmup", "episodes": 3, "robot_id": robot["id"]})
    assert refused.status_code == 409 and "'kitchen'" in refused.text
    assert client.get(f"/api/v1/sessions/{made['id']}/rounds", headers=op).json() == []


def test_the_presets_are_listed_for_the_console(client: TestClient,
                                                tokens: dict[Role, str]) -> None:
    listed = client.get("/api/v1/training/presets", headers=auth(tokens[Role.VIEWER])).json()
    assert [p["name"] for p in listed] == list(PRESETS)
    assert all(p["description"] and p["params"]["config"] for p in listed)


def test_a_session_trains_with_its_labs_preset_as_it_was_when_planned(
        tmp_path: Path) -> None:
    """A lab's preset is offered, documented and stored with the session: its rounds train
    with the settings it was planned with, even after the lab edits the file."""
    from server import manage
    from server.app import create_app

    lab = tmp_path / "lab.toml"
    lab.write_text(LAB_PRESETS)
    settings = Settings(data_dir=tmp_path / "data", training_presets=lab)
    manage.db_upgrade(settings)
    op = auth(manage.create_token(settings, Role.OPERATOR, "op", operator="op"))
    ctl = auth(manage.create_token(settings, Role.CONTROL, "ctl", operator="ctl"))
    with TestClient(create_app(settings)) as client:
        names = [p["name"] for p in client.get("/api/v1/training/presets", headers=op).json()]
        assert names == ["quick", "small", "paper", "tiny"]
        enum = client.get("/openapi.json").json()["components"]["schemas"]["TrainingPlan"][
            "properties"]["preset"]["enum"]
        assert enum == ["paper", "quick", "small", "tiny"]
        session = _session(client, op, "tiny", {"preset": "tiny"})
        rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op,
                          json={"kind": "warmup"}).json()
        data = episode_archive(tmp_path / "e", session["id"], round_id=rnd["id"])
        assert client.post("/api/v1/episodes", content=data, headers={
            **ctl, "Content-Type": "application/x-tar"}).status_code == 201
    lab.write_text(LAB_PRESETS.replace("steps = 30", "steps = 99999"))
    with TestClient(create_app(Settings(data_dir=tmp_path / "data",
                                        training_presets=lab))) as client:
        closed = client.post(f"/api/v1/rounds/{rnd['id']}/close", headers=op).json()
        job = client.get(f"/api/v1/jobs/{closed['training_job_id']}", headers=op).json()
        assert job["params"] == {"steps": 30, "policy": {"down_dims": [16, 32]},
                                 "name": "tiny-round-0", "obs": "state"}


def test_on_a_real_robot_each_next_episode_waits_for_the_operators_reset(
        client: TestClient, tokens: dict[Role, str], tmp_path: Path) -> None:
    op, ctl = auth(tokens[Role.OPERATOR]), tokens[Role.CONTROL]
    real = register_robot(client, ctl, "real-robot", backend="hardware")
    session = _session(client, op, "on the real robot", {"preset": "quick"})
    rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op, json={
        "kind": "warmup", "episodes": 2, "robot_id": real["id"]}).json()
    assert len(_starts(client, op, real, rnd["id"])) == 1  # the operator just set it up
    assert rnd["awaiting_reset"] is False
    nxt = f"/api/v1/rounds/{rnd['id']}/next"
    early = client.post(nxt, headers=op)
    assert early.status_code == 409 and "an episode is running or on its way" in early.text
    data = episode_archive(tmp_path / "1", session["id"], round_id=rnd["id"])
    assert client.post("/api/v1/episodes", content=data, headers={
        **auth(ctl), "Content-Type": "application/x-tar"}).status_code == 201
    waiting = client.get(f"/api/v1/sessions/{session['id']}/rounds", headers=op).json()[0]
    assert waiting["awaiting_reset"] is True and waiting["status"] == "open"
    assert len(_starts(client, op, real, rnd["id"])) == 1  # nothing until the reset
    confirmed = client.post(nxt, headers=op)
    assert confirmed.status_code == 200 and confirmed.json()["awaiting_reset"] is False
    assert len(_starts(client, op, real, rnd["id"])) == 2
    assert {s["issued_by"] for s in _starts(client, op, real, rnd["id"])} == {
        "operator-person"}
    assert client.post(nxt, headers=op).status_code == 409  # a double click starts one
    data = episode_archive(tmp_path / "2", session["id"], round_id=rnd["id"])
    assert client.post("/api/v1/episodes", content=data, headers={
        **auth(ctl), "Content-Type": "application/x-tar"}).status_code == 201
    done = client.get(f"/api/v1/sessions/{session['id']}/rounds", headers=op).json()[0]
    assert (done["status"], done["awaiting_reset"]) == ("closed", False)  # all there
    closed = client.post(nxt, headers=op)
    assert closed.status_code == 409 and "it is closed" in closed.text
    by_hand = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op,
                          json={"kind": "warmup"}).json()
    refused = client.post(f"/api/v1/rounds/{by_hand['id']}/next", headers=op)
    assert refused.status_code == 409 and "run by hand" in refused.text
    assert client.post("/api/v1/rounds/no-such-round/next", headers=op).status_code == 404
