"""Helpers shared by the server tests (importable: tests/ is on sys.path)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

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
