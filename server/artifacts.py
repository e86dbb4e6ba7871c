"""Content-addressed blob store on disk: <root>/<sha[:2]>/<sha>. A blob is streamed to a
temp file while hashing, checked, then renamed into place, so a reader never sees a
partial file and storing the same bytes twice keeps one copy."""

from __future__ import annotations

import errno
import fcntl
import hashlib
import logging
import os
import re
import shutil
import tempfile
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import anyio

from contract.episode import fsync_path

log = logging.getLogger(__name__)

SHA256_RE = re.compile(r"[0-9a-f]{64}")


class ArtifactError(Exception):
    """Refused upload; nothing was stored."""


class TooLarge(ArtifactError):
    pass


class StoreFull(ArtifactError):
    """The disk under the store has no room; what was being written is gone again."""


_NO_ROOM = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


@contextmanager
def room_errors(root: Path) -> Iterator[None]:
    """Turns the kernel's no-room errors into StoreFull, which the API answers with 507."""
    try:
        yield
    except OSError as e:
        if e.errno not in _NO_ROOM:
            raise
        raise StoreFull(f"the artifact store at {root} has no room ({e.strerror}); "
                        "nothing was stored: free disk space and retry") from e


def _tree_size(path: Path) -> int:
    try:
        if path.is_dir() and not path.is_symlink():
            return sum(p.lstat().st_size for p in path.rglob("*") if not p.is_dir())
        return path.lstat().st_size
    except OSError:
        return 0


@dataclass
class Staged:
    path: Path
    sha256: str
    size: int


# Beside the scratch folder, held shared by every server process that uses it.
INCOMING_LOCK = ".incoming.lock"


class ArtifactStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.incoming = self.root / ".incoming"
        self.incoming.mkdir(parents=True, exist_ok=True)
        self._lock_fd: int | None = None

    def open(self) -> tuple[int, int] | None:
        """Take part in the scratch folder; when no other server process uses it, first
        sweep what uploads and unpacks cut short (a kill, a power cut) left there, as
        PostgreSQL clears its temporary files at start. Returns (entries, bytes) removed,
        or None where another process's uploads may be in flight."""
        fd = os.open(self.root / INCOMING_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
        self._lock_fd = fd
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fcntl.flock(fd, fcntl.LOCK_SH)
            log.info("%s is in use by another server process: not swept", self.incoming)
            return None
        removed = freed = 0
        for entry in self.incoming.iterdir():
            size = _tree_size(entry)
            try:
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
            except OSError as e:
                log.warning("could not remove %s from the scratch folder: %s", entry, e)
                continue
            removed, freed = removed + 1, freed + size
        fcntl.flock(fd, fcntl.LOCK_SH)  # from now on others see the folder in use
        if removed:
            log.warning("swept %d entries (%d bytes) that uploads cut short left in %s",
                        removed, freed, self.incoming)
        return removed, freed

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the lock
            self._lock_fd = None

    def path(self, sha256: str) -> Path:
        if not SHA256_RE.fullmatch(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    async def receive(self, chunks: AsyncIterator[bytes], max_bytes: int) -> Staged:
        """Stream into a temp file; refuses (and deletes) past max_bytes."""
        fd, name = tempfile.mkstemp(dir=self.incoming)
        digest, size = hashlib.sha256(), 0
        try:
            with room_errors(self.root), os.fdopen(fd, "wb") as out:
                async for chunk in chunks:
                    size += len(chunk)
                    if size > max_bytes:
                        raise TooLarge(f"upload exceeds the limit of {max_bytes} bytes")
                    digest.update(chunk)
                    await anyio.to_thread.run_sync(out.write, chunk)
                await anyio.to_thread.run_sync(_sync, out)
        except BaseException:
            os.unlink(name)
            raise
        return Staged(Path(name), digest.hexdigest(), size)

    def keep(self, staged: Staged) -> Path:
        """Move a checked upload into place; a blob already stored is kept as it is."""
        target = self.path(staged.sha256)
        if target.is_file() and target.stat().st_size == staged.size:
            self.discard(staged)
            return target
        # Missing, or truncated (a disk fault): the staged bytes, proven by their hash,
        # take its place.
        with room_errors(self.root):
            if not target.parent.is_dir():
                target.parent.mkdir(exist_ok=True)
                fsync_path(self.root)
        os.replace(staged.path, target)  # same file system: a rename needs no room
        # The rename is on disk only once its directory is: before, a power cut could take
        # the blob of an upload already answered 201 (the robot then never sends it again).
        fsync_path(target.parent)
        return target

    @staticmethod
    def discard(staged: Staged) -> None:
        staged.path.unlink(missing_ok=True)


def _sync(file: object) -> None:
    file.flush()  # type: ignore[attr-defined]
    os.fsync(file.fileno())  # type: ignore[attr-defined]
