"""`robocopilot export|import --format lerobot`: a session's episodes as a LeRobot v3.0
dataset, and a LeRobot dataset as a session's warm-up demonstrations.

Both work on the server's own database and artifact store (`server.settings.Settings`:
ROBOCOPILOT_DATA_DIR / ROBOCOPILOT_DATABASE_URL), like `robocopilot db upgrade`. Import
goes through the server's upload path (`server.api.routes.episodes._ingest`: validation,
content hash, artifact row, episode row) called in-process, so an imported episode is
exactly what an upload would have stored. A running server's console learns of them on its
next listing (no live event: the event broker lives in the server process).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from robocopilot.args import UsageError

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from contract.lerobot import JointNames
    from server.settings import Settings


def _settings() -> Settings:
    from pydantic import ValidationError

    from server.settings import Settings

    try:
        return Settings()
    except ValidationError as exc:
        raise UsageError(str(exc)) from None


def _factory(settings: Settings) -> sessionmaker[Session]:
    from server.db import make_engine, session_factory

    return session_factory(make_engine(settings.sqlalchemy_url))


def _check_format(args: argparse.Namespace) -> None:
    if args.format != "lerobot":
        raise UsageError(f"unknown format {args.format!r}; supported: lerobot")


def _session_task(factory: sessionmaker[Session], session_id: str) -> str:
    from sqlalchemy.exc import SQLAlchemyError

    from server.models import TeachingSession

    try:
        with factory() as db:
            row = db.get(TeachingSession, session_id)
    except SQLAlchemyError as exc:
        raise UsageError(f"cannot read the server database: {exc.__class__.__name__}: "
                         f"{str(exc).splitlines()[0]}") from None
    if row is None:
        raise UsageError(f"unknown session {session_id}")
    return row.task


def _joint_names() -> JointNames:
    from control.robot import models
    from control.session.recording import joint_names

    return joint_names(models.follower())


def _episode_folders(paths: list[Path]) -> list[Path]:
    """The recorded episodes under ``paths``: each an episode folder, or a folder of them
    (what `control --out` writes), discarded ones left out, oldest first."""
    from contract.episode import EpisodeError, read_meta

    found: list[Path] = []
    for path in paths:
        if not path.is_dir():
            raise UsageError(f"{path} is not a directory")
        found += [path] if (path / "episode.json").is_file() else sorted(
            p for p in path.iterdir() if (p / "episode.json").is_file())
    try:
        metas = {p: read_meta(p) for p in found}
    except EpisodeError as exc:
        raise UsageError(f"cannot read an episode: {exc}") from None
    kept = [p for p in found if not metas[p].labels.discarded]
    if not kept:
        raise UsageError(f"no episodes to export under {', '.join(map(str, paths))}")
    return sorted(kept, key=lambda p: (metas[p].created_at, metas[p].episode_id))


def _cmd_export(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from contract.episode import EpisodeError, unpack
    from contract.lerobot import LeRobotError, export_lerobot
    from server.artifacts import ArtifactStore
    from server.models import Episode

    def export(dirs: list[Path]) -> None:
        try:
            export_lerobot(dirs, Path(args.dir), names=_joint_names(), robot_type=args.robot_type,
                           task_text=args.task_text)
        except (OSError, EpisodeError, LeRobotError) as exc:
            raise UsageError(str(exc)) from None

    _check_format(args)
    if args.folders:  # recorded by a control process, no server involved
        dirs = _episode_folders([Path(p) for p in args.folders])
        export(dirs)
        print(f"exported {len(dirs)} episodes to {args.dir}")
        return 0
    settings = _settings()
    factory = _factory(settings)
    _session_task(factory, args.session)
    with factory() as db:
        rows = list(db.scalars(select(Episode).where(Episode.session_id == args.session,
                                                     Episode.discarded.is_(False))
                               .order_by(Episode.recorded_at, Episode.id)))
    if not rows:
        raise UsageError(f"session {args.session} has no episodes to export")
    store = ArtifactStore(settings.artifacts_dir)
    with tempfile.TemporaryDirectory(prefix="robocopilot-export-") as tmp:
        try:
            dirs = [unpack(store.path(row.artifact_sha256).read_bytes(), Path(tmp) / row.id,
                           settings.max_upload_bytes) for row in rows]
        except (OSError, EpisodeError) as exc:
            raise UsageError(str(exc)) from None
        export(dirs)
    print(f"exported {len(rows)} episodes of session {args.session} to {args.dir}")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from fastapi import HTTPException

    from contract.episode import pack
    from contract.lerobot import LeRobotError, import_lerobot
    from server.api.routes.episodes import _ingest
    from server.artifacts import ArtifactStore, Staged

    _check_format(args)
    settings = _settings()
    factory = _factory(settings)
    task = _session_task(factory, args.session)
    store = ArtifactStore(settings.artifacts_dir)
    with tempfile.TemporaryDirectory(prefix="robocopilot-import-") as tmp:
        try:
            paths = import_lerobot(Path(args.dir), Path(tmp), session_id=args.session,
                                   names=_joint_names(),
                                   operator=args.operator, task=task)
        except LeRobotError as exc:
            raise UsageError(str(exc)) from None
        for path in paths:
            data = pack(path)
            fd, name = tempfile.mkstemp(dir=store.incoming)
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            staged = Staged(Path(name), hashlib.sha256(data).hexdigest(), len(data))
            try:
                _ingest(factory, store, staged, settings.max_upload_bytes)
            except HTTPException as exc:
                raise UsageError(f"episode {path.name} refused: {exc.detail}") from None
    print(f"imported {len(paths)} episodes into session {args.session} as warm-up "
          "demonstrations")
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    export = sub.add_parser("export", help="write a session's episodes as a dataset")
    source = export.add_mutually_exclusive_group(required=True)
    source.add_argument("--session", help="teaching session id (the server's episodes)")
    source.add_argument("--from", dest="folders", action="append", metavar="DIR",
                        help="episode folders, or folders of them as `control --out` "
                             "writes, with no server (repeatable)")
    export.add_argument("--format", required=True, help="lerobot: a LeRobot v3.0 dataset")
    export.add_argument("--robot-type", default="robocopilot", help="info.json robot_type")
    export.add_argument("--task-text", help="language instruction for every episode "
                                            "(default: the episode's task name)")
    export.add_argument("dir", help="output directory (must not exist or be empty)")
    export.set_defaults(func=_cmd_export)

    imp = sub.add_parser("import", help="bring a dataset in as warm-up demonstrations")
    imp.add_argument("--session", required=True, help="teaching session id")
    imp.add_argument("--format", required=True, help="lerobot: a LeRobot v3.0 dataset")
    imp.add_argument("--operator", default="lerobot-import",
                     help="operator name the episodes carry")
    imp.add_argument("dir", help="dataset directory (meta/info.json, data/, videos/)")
    imp.set_defaults(func=_cmd_import)
