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
from srvtest import auth, episode_archive

from contract.training_presets import PRESETS, job_params
from server.models import JobKind, Role, RoundKind, RoundStatus
from server.rounds import RoundState, Step, TrainingPlan, next_step, training_after

# -- the rules, pure ---------------------------------------------------------------------


@given(kind=st.sampled_from(RoundKind), status=st.sampled_from(RoundStatus),
       target=st.none() | st.integers(1, 50), kept=st.integers(0, 60),
       robot=st.none() | st.just("robot-1"))
def test_a_round_starts_episodes_only_while_it_lacks_them(
        kind: RoundKind, status: RoundStatus, target: int | None, kept: int,
        robot: str | None) -> None:
    step = next_step(RoundState(kind, status, target, kept, robot))
    if status is RoundStatus.CLOSED or target is None:
        assert step is Step.WAIT  # closed, or run by hand: nothing happens by itself
    elif kept >= target:
        assert step is Step.CLOSE
    else:
        assert step is (Step.START_EPISODE if robot else Step.WAIT)


def test_what_training_follows_each_kind_of_round() -> None:
    continual = TrainingPlan(method="continual", preset="quick")
    batched = TrainingPlan(method="batched", preset="small")
    warmup = training_after(RoundKind.WARMUP, None, continual, "s-round-0")
    assert warmup is not None and warmup.kind is JobKind.FROM_SCRATCH
    assert warmup.params == {"config": "small", "steps": 800, "name": "s-round-0"}
    finetune = training_after(RoundKind.DAGGER, "p1", continual, "s-round-1")
    assert finetune is not None and (finetune.kind, finetune.base_policy_id) == (
        JobKind.FINETUNE, "p1")
    assert finetune.params["steps"] == PRESETS["quick"].finetune_steps
    scratch = training_after(RoundKind.DAGGER, "p1", batched, "s-round-1")
    assert scratch is not None and (scratch.kind, scratch.base_policy_id) == (
        JobKind.FROM_SCRATCH, None)
    assert scratch.params == job_params("small", name="s-round-1", finetune=False)
    assert training_after(RoundKind.EVALUATION, "p1", continual, "x") is None
    assert training_after(RoundKind.WARMUP, None, TrainingPlan(auto=False), "x") is None
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        TrainingPlan(preset="huge")


# -- through the API -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def robot(client: TestClient, tokens: dict[Role, str]) -> dict[str, Any]:
    made = client.post("/api/v1/robots", headers=auth(tokens[Role.CONTROL]), json={
        "name": "rounds-robot", "backend": "sim", "task": "pick"})
    assert made.status_code == 200, made.text
    return dict(made.json())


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
    assert session["training"] == {"method": "continual", "preset": "quick", "auto": True}
    rnd = client.post(f"/api/v1/sessions/{session['id']}/rounds", headers=op, json={
        "kind": "warmup", "episodes": 3, "robot_id": robot["id"]}).json()
    assert (rnd["target_episodes"], rnd["robot_id"]) == (3, robot["id"])
    # One episode at a time: the next is started when the one before is stored.
    for n in range(1, 4):
        starts = _starts(client, op, robot, rnd["id"])
        assert len(starts) == n, starts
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
    assert job["params"] == {"config": "small", "steps": 800, "name": "warm-up of 3-round-0"}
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
    assert bad_preset.status_code == 422 and "unknown preset" in bad_preset.text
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
