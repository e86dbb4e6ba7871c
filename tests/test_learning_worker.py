"""The training worker against a real server (uvicorn on a loopback port, PostgreSQL): a queued
job is claimed, trained, uploaded and completed; a worker killed mid-job loses its lease
and the job runs again on another worker."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from services import ServerThread, new_pg_database, wait_while_moving
from test_learning_helpers import TINY_POLICY, record_demos

from contract.episode import pack
from control.tasks import make_task
from control.tasks.env import TaskEnv
from learning.policy_adapter import load_policy
from learning.worker import Worker
from robocopilot.cli import main
from server import manage
from server.models import Role
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
TINY_PARAMS: dict[str, Any] = {
    "steps": 8, "batch_size": 8, "lr": 3e-3, "warmup_steps": 2, "val_every": 4,
    "checkpoint_every": 4, "val_fraction": 0.5,
    "policy": {k: v for k, v in TINY_POLICY.to_dict().items()
               if k in ("down_dims", "kernel_size", "n_groups", "step_embed_dim",
                        "lowdim_feature_dim")}}


LEASE_S = 8.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, pg_server: str
           ) -> Iterator[dict[str, Any]]:
    # PostgreSQL, as a lab scales out (the compose file); `up`'s SQLite has the autopilot test.
    data = tmp_path_factory.mktemp("server")
    # A lease of some seconds: expiry is enforced on every touch, so on a loaded machine
    # a 2 s lease was lost between two heartbeats (a third of it apart) and the job re-run.
    settings = Settings(data_dir=data, database_url=new_pg_database(pg_server),
                        lease_seconds=LEASE_S, backoff_seconds=0.0)
    manage.db_upgrade(settings)
    tokens = {role: manage.create_token(settings, role, f"t-{role.value}",
                                        operator=f"{role.value}-person")
              for role in (Role.OPERATOR, Role.WORKER)}
    with ServerThread(settings) as srv:
        url = srv.url
        operator = httpx.Client(base_url=url + "/api/v1",
                                headers={"Authorization": f"Bearer {tokens[Role.OPERATOR]}"})
        sid = operator.post("/sessions", json={"name": "worker test", "task": "pick"}).json()["id"]
        episodes = record_demos(tmp_path_factory.mktemp("episodes"), 3, session_id=sid,
                                seconds=1.0)
        for ep in episodes:
            assert operator.post("/episodes", content=pack(ep)).status_code == 201
        # The operator discards one: the worker must follow the server's label.
        discarded = episodes[-1].name
        assert operator.patch(f"/episodes/{discarded}/labels",
                              json={"discarded": True}).status_code == 200
        yield {"url": url, "worker_token": tokens[Role.WORKER], "operator": operator,
               "session": sid, "discarded": discarded}
        operator.close()


def _enqueue(server: dict[str, Any], **params: Any) -> str:
    body = {"kind": "from_scratch", "session_id": server["session"],
            "params": {**TINY_PARAMS, **params}}
    response = server["operator"].post("/jobs", json=body)
    assert response.status_code == 201, response.text
    job_id: str = response.json()["id"]
    return job_id


def _job(server: dict[str, Any], job_id: str) -> dict[str, Any]:
    job: dict[str, Any] = server["operator"].get(f"/jobs/{job_id}").json()
    return job


def _job_progress(server: dict[str, Any], job_id: str) -> object:
    """What a job changes as it runs (not its heartbeat, which a hung job still sends)."""
    job = _job(server, job_id)
    return job["status"], job["progress"], job["attempts"], len(job["log_tail"])


def _finetune(server: dict[str, Any], worker: Worker, base_policy_id: str) -> dict[str, Any]:
    """A short fine-tune job of a policy, run by ``worker``; the policy it registered."""
    body = {"kind": "finetune", "session_id": server["session"],
            "base_policy_id": base_policy_id, "params": {"steps": 3, "batch_size": 4}}
    tune_id = server["operator"].post("/jobs", json=body).json()["id"]
    assert worker.run_once()
    tuned = _job(server, tune_id)
    assert tuned["status"] == "succeeded", tuned
    policy: dict[str, Any] = server["operator"].get(
        f"/policies/{tuned['result']['policy_id']}").json()
    return policy


def test_worker_claims_trains_uploads_and_completes(server: dict[str, Any], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    job_id = _enqueue(server, seed=1)
    worker = Worker(server["url"], server["worker_token"], name="w-1", workdir=tmp_path)
    assert worker.run_once()
    job = _job(server, job_id)
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0 and "loss" in job["log_tail"]
    policy = server["operator"].get(f"/policies/{job['result']['policy_id']}").json()
    assert policy["job_id"] == job_id and len(policy["episode_ids"]) == 2
    assert server["discarded"] not in policy["episode_ids"]
    blob = server["operator"].get(f"/artifacts/{policy['checkpoint_sha256']}")
    path = tmp_path / "downloaded.pt"
    path.write_bytes(blob.content)
    env = TaskEnv(make_task("pick"))
    chunk = load_policy(path, num_inference_steps=2).infer([env.reset(0)])
    env.sim.close()
    assert chunk.shape == (16, 20) and np.isfinite(chunk).all()
    # `robocopilot control --policy` loads it and drives the simulated robot with it (the
    # tiny policy is poor: the simulated operator takes over after its first steps).
    capsys.readouterr()
    assert main(["control", "--task", "pick", "--policy", str(path), "--json"]) == 0
    [episode] = json.loads(capsys.readouterr().out.splitlines()[-1])["episodes"]
    assert episode["steps"] > episode["human_steps"], episode
    # Nothing else waits: the next claim is empty.
    assert not worker.run_once()

    # A fine-tune of that policy names it as parent.
    child = _finetune(server, worker, policy["id"])
    assert child["parent_id"] == policy["id"]


def test_bad_params_fail_the_job_without_retry(server: dict[str, Any], tmp_path: Path) -> None:
    job_id = _enqueue(server, stepz=3)
    assert Worker(server["url"], server["worker_token"], name="w-2", workdir=tmp_path).run_once()
    job = _job(server, job_id)
    assert job["status"] == "failed" and "stepz" in job["error"] and job["attempts"] == 1


def test_a_killed_worker_loses_its_lease_and_the_job_runs_again(server: dict[str, Any],
                                                                tmp_path: Path) -> None:
    job_id = _enqueue(server, steps=400, seed=2)
    code = ("import sys; from learning.worker import Worker; "
            "Worker(sys.argv[1], sys.argv[2], name='doomed', workdir=sys.argv[3]).run_once()")
    proc = subprocess.Popen([sys.executable, "-c", code, server["url"], server["worker_token"],
                             str(tmp_path / "doomed")], cwd=ROOT,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 60
        while (job := _job(server, job_id))["progress"] == 0.0:
            assert time.monotonic() < deadline and proc.poll() is None, job
            time.sleep(0.1)
        assert job["status"] == "running" and job["worker"] == "doomed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # A second worker, after the lease ran out, gets the job again and finishes it (a
    # shorter run: the same params would only cost time). A read shows the expiry.
    deadline = time.monotonic() + LEASE_S + 60
    while _job(server, job_id)["status"] != "queued":
        assert time.monotonic() < deadline, _job(server, job_id)
        time.sleep(0.2)
    rescuer = Worker(server["url"], server["worker_token"], name="rescuer", workdir=tmp_path)
    claimed = rescuer.client.post("/jobs/claim", {"worker": "rescuer"})
    assert claimed["id"] == job_id and claimed["attempts"] == 2
    claimed["params"] = {**claimed["params"], "steps": 4}
    rescuer._run_job(claimed)
    job = _job(server, job_id)
    assert job["status"] == "succeeded" and job["worker"] == "rescuer"
    # One result: the doomed attempt registered nothing, the rescue exactly one policy.
    policies = server["operator"].get("/policies").json()
    assert [p["job_id"] for p in policies].count(job_id) == 1


def test_sigterm_mid_job_gives_the_job_back_to_the_queue(server: dict[str, Any],
                                                        tmp_path: Path) -> None:
    job_id = _enqueue(server, steps=2000, seed=3)
    proc = subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "worker", "--server", server["url"],
         "--name", "stopping", "--workdir", str(tmp_path / "w"), "--poll", "0.2"],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1",
                       "ROBOCOPILOT_WORKER_TOKEN": server["worker_token"]})
    try:
        deadline = time.monotonic() + 60
        while _job(server, job_id)["progress"] == 0.0:
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)  # docker stop, systemd: the job must not be lost
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    job = _job(server, job_id)
    assert job["status"] == "queued" and job["attempts"] == 1, job
    assert "returned to the queue" in job["error"]
    assert [p["job_id"] for p in server["operator"].get("/policies").json()].count(job_id) == 0
    # Not left in the module's queue for the next test's workers.
    assert server["operator"].post(f"/jobs/{job_id}/cancel").status_code == 200


def test_two_workers_share_the_queue_and_stop_cleanly(server: dict[str, Any],
                                                      tmp_path: Path) -> None:
    # Scale-out as the README describes it: `robocopilot worker` processes that know only
    # the server's URL and a token. Each job is long enough that one worker is busy when
    # the other asks, so both get work; no job runs twice.
    procs = [subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "worker", "--server", server["url"],
         "--name", f"scale-{k}", "--workdir", str(tmp_path / f"w{k}"), "--poll", "0.2"],
        cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1",
                       "ROBOCOPILOT_WORKER_TOKEN": server["worker_token"]})
        for k in range(2)]
    try:
        jobs = [_enqueue(server, steps=200, seed=10 + k) for k in range(4)]
        def settled() -> bool:
            assert all(p.poll() is None for p in procs)
            return all(_job(server, j)["status"] == "succeeded" for j in jobs)

        wait_while_moving(settled, lambda: [_job_progress(server, j) for j in jobs],
                          "four jobs on two workers")
        done = [_job(server, j) for j in jobs]
        assert {j["worker"] for j in done} == {"scale-0", "scale-1"}
        assert all(j["attempts"] == 1 for j in done)
        policies = [j["result"]["policy_id"] for j in done]
        assert len(set(policies)) == 4
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        codes = [p.wait(timeout=60) for p in procs]
    assert codes == [0, 0]


def test_a_worker_with_two_ranks_trains_data_parallel_under_torchrun(
        server: dict[str, Any], tmp_path: Path) -> None:
    """Two training processes per job (gloo on CPU, as NCCL on two GPUs): the job's
    progress comes from rank 0, one checkpoint is registered, a fine-tune works too."""
    job_id = _enqueue(server, seed=2)
    worker = Worker(server["url"], server["worker_token"], name="w-ranks", workdir=tmp_path,
                    ranks=2)
    assert worker.run_once()
    job = _job(server, job_id)
    assert job["status"] == "succeeded", job.get("error") or job
    assert job["progress"] == 1.0 and "loss" in job["log_tail"]
    policy = server["operator"].get(f"/policies/{job['result']['policy_id']}").json()
    assert len(policy["episode_ids"]) == 2 and server["discarded"] not in policy["episode_ids"]
    assert policy["metrics"]["world_size"] == 2 and policy["metrics"]["steps"] == 8
    path = tmp_path / "downloaded.pt"
    path.write_bytes(server["operator"].get(f"/artifacts/{policy['checkpoint_sha256']}").content)
    from learning.checkpoint import load_checkpoint

    assert load_checkpoint(path).training["distributed"]["world_size"] == 2
    assert _finetune(server, worker, policy["id"])["parent_id"] == policy["id"]


def test_cancelling_a_data_parallel_job_ends_every_rank(server: dict[str, Any],
                                                        tmp_path: Path) -> None:
    import threading

    job_id = _enqueue(server, steps=100_000, checkpoint_every=100_000, val_every=100_000)
    worker = Worker(server["url"], server["worker_token"], name="w-cancel", workdir=tmp_path,
                    ranks=2)
    runner = threading.Thread(target=worker.run_once)
    runner.start()
    wait_while_moving(lambda: (_job(server, job_id)["progress"] or 0) > 0,
                      lambda: _job_progress(server, job_id), "the ranks' first progress")
    assert (_job(server, job_id)["progress"] or 0) > 0  # the ranks are training
    assert server["operator"].post(f"/jobs/{job_id}/cancel").status_code == 200
    runner.join(timeout=60)
    assert not runner.is_alive()
    assert _job(server, job_id)["status"] == "cancelled"
    # No rank outlives the job: nothing runs from this job's scratch directory any more.
    left = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout


def test_a_jobs_obs_param_chooses_what_its_policy_observes() -> None:
    from learning.config import CAMERA_IMAGE_SIZE, WRIST_CAMERAS
    from learning.worker import JobError, train_config

    config, _ = train_config({"config": "small", "obs": "cameras"})
    policy = config.policy
    assert (policy.obs, policy.cameras, policy.image_size) == (
        "cameras", WRIST_CAMERAS, CAMERA_IMAGE_SIZE)
    assert train_config({"config": "small"})[0].policy.obs == "state"
    with pytest.raises(JobError, match="obs must be one of"):
        train_config({"obs": "pixels"})


def test_a_jobs_blend_rule_param_says_what_hand_over_blends_weigh() -> None:
    from learning.worker import JobError, train_config

    assert train_config({})[0].blend_rule == "drop"
    assert train_config({"blend_rule": "weight"})[0].blend_rule == "weight"
    with pytest.raises(JobError, match="unknown blend rule 'all'; choose one of drop, weight, "
                                       "human"):
        train_config({"blend_rule": "all"})
