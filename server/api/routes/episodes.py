"""Episodes: uploaded as `contract.episode.pack` archives, validated by contract.episode,
listed, downloaded and labelled."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path as FsPath
from typing import Annotated

import anyio
from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.responses import FileResponse
from sqlalchemy import select

from contract.episode import (
    EpisodeError,
    EpisodeMeta,
    read_meta,
    unpack_file,
    validate_episode,
)
from server import round_driver
from server.api.deps import (
    BrokerDep,
    FactoryDep,
    OperatorRole,
    Reader,
    SessionDep,
    SettingsDep,
    StoreDep,
    Uploader,
    WriteSessionDep,
    conflict,
    not_found,
    unprocessable,
)
from server.api.routes.artifacts import OCTET_STREAM, receive, record
from server.api.routes.sessions import publish
from server.api.schemas import EpisodeOut, LabelsUpdate
from server.artifacts import ArtifactStore, Staged, room_errors
from server.db import writing
from server.models import Episode, Policy, Round, TeachingSession, utcnow

router = APIRouter(tags=["episodes"])


def _read_archive(store: ArtifactStore, staged: Staged, limit: int) -> EpisodeMeta:
    """Unpack (streamed from the staged file: memory stays bounded whatever the archive's
    size) and validate in a scratch dir that is always removed."""
    scratch = FsPath(tempfile.mkdtemp(dir=store.incoming))
    try:
        with room_errors(store.root):
            episode_dir = unpack_file(staged.path, scratch / "episode", limit)
        if problems := validate_episode(episode_dir):
            raise unprocessable("invalid episode: " + "; ".join(problems))
        return read_meta(episode_dir)
    except EpisodeError as e:
        raise unprocessable(f"invalid episode archive: {e}") from e
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _check_references(session: SessionDep, meta: EpisodeMeta) -> None:
    if session.get(TeachingSession, meta.session_id) is None:
        raise conflict(f"episode's session {meta.session_id} does not exist")
    if meta.round_id is not None:
        rnd = session.get(Round, meta.round_id)
        if rnd is None or rnd.session_id != meta.session_id:
            raise conflict(f"episode's round {meta.round_id} is not a round of "
                          f"session {meta.session_id}")
    if meta.policy_id is not None and session.get(Policy, meta.policy_id) is None:
        raise conflict(f"episode's policy {meta.policy_id} does not exist")


def _ingest(factory: FactoryDep, store: ArtifactStore, staged: Staged, limit: int
            ) -> tuple[Episode, bool]:
    try:
        with factory() as session:
            same = session.scalars(select(Episode).where(
                Episode.artifact_sha256 == staged.sha256).limit(1)).first()
        if same is not None:
            # These very bytes were stored before (pack is byte-identical for identical
            # content, so this is the robot's retry): no second unpack, which for a long
            # episode could outlast the robot's timeout on every retry; a blob lost since
            # (a disk fault) is stored again by ``record``.
            record(factory, store, staged)
            return same, False
        meta = _read_archive(store, staged, limit)
        with writing(factory) as session:
            existing = session.get(Episode, meta.episode_id)
            if existing is None:
                _check_references(session, meta)
            elif existing.content_hash != meta.content_hash:
                raise HTTPException(status.HTTP_409_CONFLICT,
                                    f"episode {meta.episode_id} exists with other content")
        if existing is not None:
            if store.exists(existing.artifact_sha256):
                store.discard(staged)
                return existing, False
            # The same content in other bytes (another packer) while the stored blob is
            # lost: these bytes take its place.
            artifact = record(factory, store, staged)
            with writing(factory) as session:
                healed = session.get(Episode, meta.episode_id)
                assert healed is not None
                healed.artifact_sha256, healed.size_bytes = artifact.sha256, artifact.size
                session.commit()
                return healed, False
    except BaseException:
        store.discard(staged)
        raise
    artifact = record(factory, store, staged)
    assert meta.content_hash is not None  # validate_episode checked it
    duration = ((meta.finished_at - meta.created_at).total_seconds()
                if meta.finished_at is not None else meta.num_steps / meta.fps)
    row = Episode(
        id=meta.episode_id, session_id=meta.session_id, round_id=meta.round_id,
        policy_id=meta.policy_id, artifact_sha256=artifact.sha256,
        content_hash=meta.content_hash, size_bytes=artifact.size, task=meta.task,
        operator=meta.operator, seed=meta.seed, num_steps=meta.num_steps,
        num_human_steps=meta.num_human_steps,
        # A run from the first step is a demonstration, not a take-over; recordings made
        # before 2026-12-20 declared it as one (contract.episode.intervention_segments).
        interventions=[list(s) for s in meta.interventions if s[0] > 0], duration_s=duration,
        success=meta.labels.success, subtasks=dict(meta.labels.subtasks),
        discarded=meta.labels.discarded, notes=meta.labels.notes,
        partial=meta.status.value == "partial", recorded_at=meta.created_at)
    with writing(factory) as session:
        if (raced := session.get(Episode, meta.episode_id)) is not None:
            return raced, False  # the same upload, retried concurrently, got in first
        session.add(row)
        session.commit()
    return row, True


def _advance(factory: FactoryDep, round_id: str) -> list[round_driver.Event]:
    with writing(factory) as session:
        events = round_driver.advance(session, round_id)
        session.commit()
        for _, row in events:
            session.refresh(row)  # read before the session closes, for publishing
        return events


@router.post("/episodes", status_code=status.HTTP_201_CREATED,
             summary="upload an episode archive (contract.episode.pack); idempotent",
             responses={200: {"description": "already stored"},
                        409: {"description": "another episode is stored under this id, or "
                                             "the session, round or policy the episode "
                                             "names does not exist"},
                        507: {"description": "no room left on the server's disk; nothing "
                                             "was stored"}},
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/x-tar": {"schema": {"type": "string", "format": "binary"}}}}})
async def upload_episode(
        request: Request, response: Response, factory: FactoryDep, store: StoreDep,
        settings: SettingsDep, broker: BrokerDep, _: Uploader,
        sha256: Annotated[str | None, Query(pattern=r"^[0-9a-f]{64}$",
                                            description="sha256 of the archive bytes, "
                                                        "checked before anything is kept")
                          ] = None) -> EpisodeOut:
    limit = settings.max_upload_bytes
    staged = await receive(request, store, limit, sha256, ("application/x-tar", OCTET_STREAM))
    row, created = await anyio.to_thread.run_sync(_ingest, factory, store, staged, limit)
    out = EpisodeOut.model_validate(row)
    if created:
        broker.publish("episode", out.model_dump(mode="json"))
        # A new episode changes its session's statistics as much as a label does.
        broker.publish("statistics", {"session_id": row.session_id})
        if row.round_id is not None:  # a round that runs itself starts its next episode
            publish(broker, await anyio.to_thread.run_sync(_advance, factory, row.round_id))
    else:
        response.status_code = status.HTTP_200_OK
    return out


@router.get("/episodes")
def list_episodes(session: SessionDep, _: Reader,
                  session_id: Annotated[str | None, Query(max_length=36)] = None,
                  round_id: Annotated[str | None, Query(max_length=36)] = None,
                  limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
                  offset: Annotated[int, Query(ge=0, le=1_000_000_000)] = 0
                  ) -> list[EpisodeOut]:
    query = select(Episode).order_by(Episode.recorded_at, Episode.id)
    if session_id is not None:
        query = query.where(Episode.session_id == session_id)
    if round_id is not None:
        query = query.where(Episode.round_id == round_id)
    return [EpisodeOut.model_validate(e)
            for e in session.scalars(query.limit(limit).offset(offset))]


@router.get("/episodes/{episode_id}")
def get_episode(episode_id: str, session: SessionDep, _: Reader) -> EpisodeOut:
    row = session.get(Episode, episode_id)
    if row is None:
        raise not_found("episode", episode_id)
    return EpisodeOut.model_validate(row)


@router.get("/episodes/{episode_id}/archive", response_class=FileResponse,
            responses={200: {"content": {"application/x-tar": {}}}})
def download_episode(episode_id: str, session: SessionDep, store: StoreDep, _: Reader
                     ) -> FileResponse:
    row = session.get(Episode, episode_id)
    if row is None or not store.exists(row.artifact_sha256):
        raise not_found("episode", episode_id)
    return FileResponse(store.path(row.artifact_sha256), media_type="application/x-tar",
                        filename=f"{episode_id}.tar",
                        headers={"X-Content-SHA256": row.artifact_sha256})


@router.patch("/episodes/{episode_id}/labels")
def label_episode(episode_id: str, body: LabelsUpdate, session: WriteSessionDep,
                  who: OperatorRole, broker: BrokerDep) -> EpisodeOut:
    row = session.get(Episode, episode_id)
    if row is None:
        raise not_found("episode", episode_id)
    for key, value in body.model_dump(exclude_unset=True).items():
        if value is None and key != "success":
            raise unprocessable(f"{key} may not be null")
        setattr(row, key, value)
    row.labelled_by, row.labelled_at = who.name, utcnow()
    session.commit()
    out = EpisodeOut.model_validate(row)
    broker.publish("statistics", {"session_id": row.session_id})
    return out
