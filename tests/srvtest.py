"""Helpers shared by the server tests (importable: tests/ is on sys.path)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from contract.episode import EpisodeSchema, Labels, Mode, Source, pack
from contract.recorder import EpisodeRecorder


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


SCHEMA = EpisodeSchema.of(position=("float32", (3,)))


def record_episode(root: Path, session_id: str, round_id: str | None = None,
                   steps: int = 25, human: Callable[[int], bool] = lambda i: 5 <= i < 9,
                   success: bool | None = True, cameras: dict[str, tuple[int, int]] | None = None
                   ) -> Path:
    """A real episode directory from the recorder, on a tiny schema."""
    recorder = EpisodeRecorder(root, SCHEMA, task="pick", session_id=session_id,
                               operator="sim", fps=10, cameras=cameras or {},
                               round_id=round_id, seed=1, realtime=False)
    recorder.start()
    for i in range(steps):
        frames = {cam: np.full((h, w, 3), i, np.uint8) for cam, (h, w) in
                  (cameras or {}).items()}
        recorder.append({"t": i / 10, "source": Source.HUMAN if human(i) else Source.POLICY,
                         "mode": Mode.POLICY, "position": np.full(3, i, np.float32)}, frames)
    return recorder.finish(Labels(success=success, subtasks={"grasp": True}))


def episode_archive(root: Path, session_id: str, **kwargs: object) -> bytes:
    return pack(record_episode(root, session_id, **kwargs))  # type: ignore[arg-type]


class Requester(Protocol):
    """httpx.Client, or the server's TestClient: what register_policy sends with."""

    def put(self, url: str, **kwargs: Any) -> Any: ...

    def post(self, url: str, **kwargs: Any) -> Any: ...


def register_policy(client: Requester, worker_token: str, name: str,
                    session_id: str | None = None) -> dict[str, Any]:
    """A policy as a worker registers one (its checkpoint uploaded first): rounds that a
    policy drives need one. ``client``'s base URL is the server's."""
    blob = f"{name}'s checkpoint".encode()
    sha = hashlib.sha256(blob).hexdigest()
    put = client.put(f"/api/v1/artifacts/{sha}", content=blob, headers=auth(worker_token))
    assert put.status_code in (200, 201), put.text
    created = client.post("/api/v1/policies", headers=auth(worker_token), json={
        "name": name, "checkpoint_sha256": sha, "session_id": session_id})
    assert created.status_code in (200, 201), created.text
    return dict(created.json())


def register_robot(client: Requester, control_token: str, name: str, backend: str = "sim",
                   task: str = "pick") -> dict[str, Any]:
    """A robot as its control process registers it."""
    made = client.post("/api/v1/robots", headers=auth(control_token), json={
        "name": name, "backend": backend, "task": task})
    assert made.status_code == 200, made.text
    return dict(made.json())
