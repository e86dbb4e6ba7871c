"""A stateless training worker for the server's queue, over REST.

Loop: claim a job (204: nothing to do, wait), heartbeat on a thread while the job runs
(extends the lease, reports progress and loss lines, learns of a cancel), download the
episodes the job names (or every non-discarded episode of its session) and, for a
fine-tune, the base policy's checkpoint; train; upload the checkpoint, register it as a
policy, complete the job with its metrics. Errors fail the attempt with a message (retried
by the queue unless the job itself is at fault). `stop()` (SIGTERM in the command) ends the
current job's attempt so it goes back to the queue, and the loop exits.

What is downloaded is cached under the work directory by content hash; nothing there is
needed for correctness, so any number of workers may run anywhere.

On a machine with several GPUs the worker trains each job data-parallel over all of them
(``ranks``): it starts ``torchrun ... robocopilot.cli train`` as a process group of its
own, reads rank 0's progress lines, and ends the group on a cancel or a stop.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import httpx

from contract.client import ApiClient
from contract.episode import EpisodeError, UnpackError, unpack
from learning.checkpoint import CheckpointError
from learning.config import CONFIGS, PolicyConfig, TrainConfig, observing
from learning.dataset import DatasetError

log = logging.getLogger("robocopilot.worker")
TRAINING_KINDS = ("from_scratch", "finetune")
# Job params a worker reads; anything else is refused, so a typo does not silently train
# with defaults.
TRAIN_PARAMS = frozenset(f.name for f in fields(TrainConfig)) - {"policy", "device"}
# "obs": what the policy observes (learning.config.OBSERVATIONS; a fine-tune keeps its
# base policy's).
JOB_PARAMS = TRAIN_PARAMS | {"config", "seed", "episode_ids", "policy", "name", "obs"}
MAX_EPISODE_BYTES = 64 << 30


class JobError(Exception):
    """The job cannot succeed as given (bad params, unusable data): not retried."""


class _Stopped(Exception):
    """Training was interrupted on purpose; ``reason`` says by whom."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def default_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def default_ranks() -> int:
    import torch

    return max(1, torch.cuda.device_count())


def train_config(params: dict[str, Any]) -> tuple[TrainConfig, int]:
    """A job's params as a training config and seed."""
    if unknown := set(params) - JOB_PARAMS:
        raise JobError(f"unknown job params {sorted(unknown)}; known: {sorted(JOB_PARAMS)}")
    name = params.get("config", "small")
    if name not in CONFIGS:
        raise JobError(f"config {name!r}: choose one of {sorted(CONFIGS)}")
    try:
        config = CONFIGS[name](**{k: params[k] for k in TRAIN_PARAMS if k in params})
        if "policy" in params:
            policy = PolicyConfig.from_dict({**config.policy.to_dict(), **params["policy"]})
            config = replace(config, policy=policy)
        config = observing(config, str(params.get("obs", config.policy.obs)))
        seed = int(params.get("seed", 0))
    except (TypeError, ValueError) as e:
        raise JobError(f"bad job params: {e}") from e
    return config, seed


class Worker:
    def __init__(self, server: str, token: str, name: str | None = None,
                 workdir: Path | None = None, poll_seconds: float = 5.0,
                 client: ApiClient | None = None, ranks: int | None = None) -> None:
        """``ranks``: training processes per job (default: one per GPU, one without)."""
        self.name = name or default_name()
        self.ranks = ranks if ranks is not None else default_ranks()
        self.workdir = Path(workdir or Path.home() / ".cache" / "robocopilot" / "worker")
        self.poll_seconds = poll_seconds
        self.client = client or ApiClient(server, token)
        self._stop = threading.Event()
        self.jobs_done = 0

    # -- lifecycle ----------------------------------------------------------------------
    def stop(self) -> None:
        """Finish now: the running job's attempt is given back to the queue."""
        self._stop.set()

    def run(self, max_jobs: int | None = None) -> int:
        """Claim and run jobs until stopped (or ``max_jobs`` ran); returns jobs handled."""
        handled = 0
        while not self._stop.is_set() and (max_jobs is None or handled < max_jobs):
            if self.run_once():
                handled += 1
            else:
                self._stop.wait(self.poll_seconds)
        return handled

    def run_once(self) -> bool:
        """Claim one job and run it; False when none waits."""
        response = self._request("POST", "/jobs/claim",
                                 json={"worker": self.name, "kinds": list(TRAINING_KINDS)})
        if response.status_code == 204:
            return False
        self._run_job(response.json())
        return True

    # -- HTTP -----------------------------------------------------------------------------
    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        return self.client.request(method, path, **kwargs)

    def _download(self, path: str, target: Path) -> Path:
        """GET to ``target`` (atomically), checking the server's content hash."""
        if target.exists():
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        response = self._request("GET", path)
        expected = response.headers.get("X-Content-SHA256")
        if expected is not None and hashlib.sha256(response.content).hexdigest() != expected:
            raise OSError(f"{path}: body does not match its content hash (truncated?)")
        tmp = target.with_name(f".{target.name}.{os.getpid()}")
        tmp.write_bytes(response.content)
        os.replace(tmp, target)
        return target

    # -- one job ----------------------------------------------------------------------------
    def _run_job(self, job: dict[str, Any]) -> None:
        lease = _Lease(self, job)
        lease.start()
        try:
            result = self._train_job(job, lease)
        except _Stopped as stopped:
            lease.close()
            if stopped.reason == "lease lost":
                log.warning("job %s: lease lost; another worker has it now", job["id"])
            elif stopped.reason == "cancelled":
                self._settle(job, "fail", error="cancelled by an operator", retryable=False)
            else:
                self._settle(job, "fail", error="worker stopped; job returned to the queue",
                             retryable=True)
            return
        except Exception as e:
            lease.close()
            retryable = not isinstance(e, JobError | DatasetError | CheckpointError | EpisodeError)
            log.exception("job %s failed", job["id"])
            self._settle(job, "fail", error=f"{type(e).__name__}: {e}"[:8000],
                         retryable=retryable)
            return
        lease.close()
        self._settle(job, "complete", result=result)
        self.jobs_done += 1

    def _settle(self, job: dict[str, Any], verb: str, **body: Any) -> None:
        try:
            self._request("POST", f"/jobs/{job['id']}/{verb}",
                          json={"lease": job["lease"], **body})
        except httpx.HTTPStatusError as e:
            # 409: the lease went to someone else meanwhile; their result counts.
            log.warning("job %s: %s refused: %s", job["id"], verb, e.response.text)

    def _episodes(self, job: dict[str, Any], lease: _Lease) -> list[Path]:
        params = job["params"]
        if "episode_ids" in params:
            rows = [self._request("GET", f"/episodes/{i}").json() for i in params["episode_ids"]]
        elif job["session_id"] is not None:
            rows, offset = [], 0
            while page := self._request("GET", "/episodes", params={
                    "session_id": job["session_id"], "limit": 10_000, "offset": offset}).json():
                rows += page
                offset += len(page)
        else:
            raise JobError("the job names neither episode_ids nor a session")
        # The server's labels are the current ones (an operator may discard after upload).
        rows = [r for r in rows if not r["discarded"]]
        if not rows:
            raise JobError("no episodes to train on (none, or all discarded)")
        dirs = []
        for k, row in enumerate(rows):
            lease.check()
            target = self.workdir / "episodes" / row["artifact_sha256"]
            if not target.exists():
                archive = self._download(f"/episodes/{row['id']}/archive",
                                         self.workdir / "downloads" / f"{row['id']}.tar")
                try:
                    unpack(archive.read_bytes(), target, MAX_EPISODE_BYTES)
                except UnpackError:
                    if not target.exists():  # else: a worker sharing this dir was first
                        raise
                finally:
                    archive.unlink(missing_ok=True)
            dirs.append(target)
            lease.report(log_line=f"episode {k + 1}/{len(rows)} ready")
        return dirs

    def _train_job(self, job: dict[str, Any], lease: _Lease) -> dict[str, Any]:
        from learning.train import Progress, train

        config, seed = train_config(job["params"])
        init = None
        if job["kind"] == "finetune":
            base = self._request("GET", f"/policies/{job['base_policy_id']}").json()
            sha = base["checkpoint_sha256"]
            init = self._download(f"/artifacts/{sha}", self.workdir / "checkpoints" / f"{sha}.pt")
        dirs = self._episodes(job, lease)

        started = time.monotonic()

        def on_progress(p: Progress) -> None:
            line = f"step {p.step}/{p.total} loss {p.loss:.5f}"
            if p.val_loss is not None:
                line += f" val_loss {p.val_loss:.5f}"
            point = None
            if math.isfinite(p.loss):  # a diverged step is in the log, not on the curve
                val = p.val_loss if p.val_loss is not None and math.isfinite(p.val_loss) else None
                point = {"step": p.step, "total": p.total, "loss": p.loss, "val_loss": val,
                         "elapsed_s": time.monotonic() - started}
            lease.report(progress=p.step / p.total, log_line=line, point=point)
            lease.check()

        out = self.workdir / "jobs" / job["id"] / "policy.pt"
        if self.ranks > 1:
            metrics, episode_ids = self._train_ranks(dirs, config, out, init, seed,
                                                     on_progress)
        else:
            result = train(dirs, config, out, init_checkpoint=init, seed=seed,
                           progress_callback=on_progress)
            metrics, episode_ids = result.metrics(), result.episode_ids + result.val_episode_ids
        lease.check()
        data = out.read_bytes()
        sha = hashlib.sha256(data).hexdigest()
        self._request("PUT", f"/artifacts/{sha}", content=data,
                      headers={"Content-Type": "application/octet-stream"})
        policy = self._request("POST", "/policies", json={
            "name": job["params"].get("name", f"{job['kind']}-{job['id'][:8]}"),
            "session_id": job["session_id"], "checkpoint_sha256": sha,
            "parent_id": job["base_policy_id"], "job_id": job["id"],
            "episode_ids": episode_ids, "metrics": metrics}).json()
        out.unlink()
        return {"policy_id": policy["id"], "checkpoint_sha256": sha, "metrics": metrics}


    def _train_ranks(self, dirs: list[Path], config: TrainConfig, out: Path,
                     init: Path | None, seed: int, on_progress: Callable[[Any], None]
                     ) -> tuple[dict[str, Any], list[str]]:
        """The job trained by ``self.ranks`` processes under torchrun."""
        from learning.checkpoint import load_checkpoint
        from learning.train import Progress

        out.parent.mkdir(parents=True, exist_ok=True)
        spec = out.with_name("train-config.json")
        spec.write_text(json.dumps(config.to_dict()))
        torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
        command = [torchrun, "--standalone", f"--nproc-per-node={self.ranks}", "-m",
                   "robocopilot.cli", "train", "--out", str(out), "--seed", str(seed),
                   "--config-file", str(spec), "--progress-lines",
                   *(a for d in dirs for a in ("--episodes", str(d))),
                   *(("--init", str(init)) if init is not None else ())]
        # A group of its own: a cancel or a stop ends every rank, not only torchrun.
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, start_new_session=True)
        errors: list[str] = []
        drain = threading.Thread(target=lambda: errors.extend(process.stderr or ()),
                                 daemon=True)
        drain.start()
        final: dict[str, Any] = {}
        try:
            for text in process.stdout or ():
                if not text.startswith("{"):
                    continue
                message = json.loads(text)
                if "progress" in message:
                    p = message["progress"]
                    on_progress(Progress(p["step"], p["total"], p["loss"], p["val_loss"]))
                else:
                    final = message
            if process.wait() != 0:
                raise RuntimeError(f"torchrun exited with {process.returncode}: "
                                   + "".join(errors[-20:])[-4000:])
        finally:
            if process.poll() is None:
                _end_group(process)
            drain.join(timeout=5)
        training = load_checkpoint(out).training
        metrics = {k: v for k, v in final.items() if k not in ("checkpoint",)}
        return metrics, training["episode_ids"] + training["val_episode_ids"]


def _end_group(process: subprocess.Popen[str]) -> None:
    """SIGTERM to every rank, SIGKILL to what is left after 10 s."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    except ProcessLookupError:
        pass


class _Lease:
    """Heart-beats a claimed job on a thread, every third of its lease."""

    def __init__(self, worker: Worker, job: dict[str, Any]) -> None:
        self.worker, self.job = worker, job
        self.interval = _heartbeat_interval(job)
        self._lock = threading.Lock()
        self._progress: float | None = None
        self._lines: list[str] = []
        self._points: list[dict[str, Any]] = []  # the training curve since the last beat
        self._closed = threading.Event()
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._thread = threading.Thread(target=self._beat_loop, daemon=True,
                                        name=f"lease-{job['id'][:8]}")

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Stop beating; the last progress and log lines still go out (a short job may end
        between two beats)."""
        self._closed.set()
        self._thread.join(timeout=30)
        if not self.lost.is_set():
            self.beat()

    def report(self, progress: float | None = None, log_line: str = "",
               point: dict[str, Any] | None = None) -> None:
        with self._lock:
            if progress is not None:
                self._progress = progress
            if log_line:
                self._lines.append(log_line)
            if point is not None:
                self._points.append(point)

    def check(self) -> None:
        """Raise _Stopped if training should end now."""
        if self.lost.is_set():
            raise _Stopped("lease lost")
        if self.cancelled.is_set():
            raise _Stopped("cancelled")
        if self.worker._stop.is_set():
            raise _Stopped("worker stopped")

    def _beat_loop(self) -> None:
        while not self._closed.wait(self.interval):
            self.beat()

    def beat(self) -> None:
        with self._lock:
            progress, lines, self._lines = self._progress, self._lines, []
            points, self._points = self._points[-1000:], []  # the server takes 1000 a beat
        body: dict[str, Any] = {"lease": self.job["lease"], "points": points,
                                "log": "".join(f"{line}\n" for line in lines)[-64_000:]}
        if progress is not None:
            body["progress"] = min(1.0, max(0.0, progress))
        try:
            answer = self.worker._request("POST", f"/jobs/{self.job['id']}/heartbeat", json=body)
        except httpx.HTTPStatusError as e:
            if e.response.status_code in (404, 409):
                self.lost.set()
            return
        except httpx.TransportError:
            return  # retried inside; the next beat tries again while the lease lasts
        if answer.json().get("cancel_requested"):
            self.cancelled.set()


def _heartbeat_interval(job: dict[str, Any]) -> float:
    from datetime import datetime

    try:
        lease = (datetime.fromisoformat(job["lease_expires_at"])
                 - datetime.fromisoformat(job["heartbeat_at"])).total_seconds()
    except (KeyError, TypeError, ValueError):
        lease = 60.0
    return max(0.2, lease / 3)


def serve(server: str, token: str, name: str | None = None, workdir: Path | None = None,
          poll_seconds: float = 5.0, ranks: int | None = None) -> int:
    """Run a worker until SIGTERM or SIGINT; returns the number of jobs it handled."""
    worker = Worker(server, token, name, workdir, poll_seconds, ranks=ranks)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: worker.stop())
    try:
        return worker.run()
    finally:
        worker.client.close()
