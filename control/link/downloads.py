"""What the control process fetches from the server: a policy's checkpoint (verified by
its hash, kept for the next time) and a stored episode to replay. Streamed to disk, so a
large file never sits in memory."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import httpx

from contract.client import ApiClient


class RejectedError(RuntimeError):
    """The server answered 4xx: not retried as it is."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


def checkpoint(api: ApiClient, sha: str, target: Path, timeout: float) -> Path:
    """The artifact ``sha`` at ``target``: fetched unless a file with that hash is there."""
    if target.exists() and _sha256_file(target) == sha:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # Named for this process: another control process may share the directory.
    partial = target.with_name(f".{target.name}.{os.getpid()}.part")
    digest = _stream(api, f"/artifacts/{sha}", partial, timeout, f"checkpoint {sha}")
    if digest != sha:
        partial.unlink()
        raise RejectedError(f"checkpoint {sha} arrived with another hash")
    partial.replace(target)
    return target


def episode(api: ApiClient, episode_id: str, target: Path, timeout: float) -> Path:
    """A stored episode's archive (contract.episode.pack) at ``target``."""
    target.parent.mkdir(parents=True, exist_ok=True)
    _stream(api, f"/episodes/{episode_id}/archive", target, timeout, f"episode {episode_id}")
    return target


def _stream(api: ApiClient, path: str, target: Path, timeout: float, what: str) -> str:
    """GET ``path`` into ``target``; the sha256 of what arrived."""
    digest = hashlib.sha256()
    try:
        with api.stream("GET", path, timeout=timeout) as response, target.open("wb") as f:
            for chunk in response.iter_bytes():
                digest.update(chunk)
                f.write(chunk)
    except httpx.HTTPStatusError as e:
        raise RejectedError(f"{what}: {e.response.status_code}", e.response.status_code) from e
    return digest.hexdigest()


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
