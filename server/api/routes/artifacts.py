"""Blobs (checkpoints, episode archives), streamed in and out, addressed by sha256."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, Response, status
from fastapi.responses import FileResponse
from sqlalchemy.exc import IntegrityError

from server.api.deps import (
    ArtifactWriter,
    FactoryDep,
    Reader,
    SessionDep,
    SettingsDep,
    StoreDep,
    not_found,
)
from server.api.schemas import ArtifactOut
from server.artifacts import ArtifactStore, Staged, TooLarge
from server.db import writing
from server.models import Artifact

router = APIRouter(tags=["artifacts"])
Sha256 = Annotated[str, Path(pattern=r"^[0-9a-f]{64}$", description="sha256 of the bytes")]


def check_length(request: Request, limit: int) -> None:
    """Refuse a declared oversize body before reading a byte of it."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE,
                            f"body of {declared} bytes exceeds the limit of {limit} bytes")


OCTET_STREAM = "application/octet-stream"


def check_content_type(request: Request, accepted: tuple[str, ...]) -> None:
    """415 for a body declared as something this route does not take (a JSON or form
    body sent to an upload by mistake); a body with no Content-Type is taken as raw."""
    declared = request.headers.get("content-type")
    if declared is None:
        return
    media = declared.split(";", 1)[0].strip().lower()
    if media not in accepted:
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            f"Content-Type {media or '(empty)'} is not taken here: send the "
                            f"raw bytes as {' or '.join(accepted)}")


async def receive(request: Request, store: ArtifactStore, limit: int,
                  expected: str | None, accepted: tuple[str, ...] = (OCTET_STREAM,)
                  ) -> Staged:
    check_content_type(request, accepted)
    check_length(request, limit)
    try:
        staged = await store.receive(request.stream(), limit)
    except TooLarge as e:
        raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, str(e)) from e
    if expected is not None and staged.sha256 != expected:
        store.discard(staged)
        raise HTTPException(status.HTTP_400_BAD_REQUEST,
                            f"content hash mismatch: body has sha256 {staged.sha256}, "
                            f"expected {expected} (truncated or corrupted upload?)")
    if staged.size == 0:
        store.discard(staged)
        raise HTTPException(status.HTTP_400_BAD_REQUEST, "empty body")
    return staged


def record(factory: FactoryDep, store: ArtifactStore, staged: Staged) -> Artifact:
    """Store the blob and its row; a blob already known is neither copied nor re-added."""
    store.keep(staged)
    with writing(factory) as session:
        row = session.get(Artifact, staged.sha256)
        if row is None:
            row = Artifact(sha256=staged.sha256, size=staged.size)
            session.add(row)
            try:
                session.commit()
            except IntegrityError:  # a concurrent upload of the same bytes won
                session.rollback()
                row = session.get(Artifact, staged.sha256)
                assert row is not None
        return row


@router.put("/artifacts/{sha256}", summary="upload a blob (raw body); idempotent by hash",
            responses={201: {"model": ArtifactOut},
                       507: {"description": "no room left on the server's disk; nothing "
                                            "was stored"}},
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/octet-stream": {"schema": {"type": "string",
                                                        "format": "binary"}}}}})
async def put_artifact(sha256: Sha256, request: Request, response: Response,
                       factory: FactoryDep, store: StoreDep, settings: SettingsDep,
                       _: ArtifactWriter) -> ArtifactOut:
    with factory() as session:
        existing = session.get(Artifact, sha256)
        if existing is not None and store.exists(sha256):
            return ArtifactOut.model_validate(existing)
    staged = await receive(request, store, settings.max_upload_bytes, sha256)
    response.status_code = status.HTTP_201_CREATED
    return ArtifactOut.model_validate(record(factory, store, staged))


@router.get("/artifacts/{sha256}", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}}})
def get_artifact(sha256: Sha256, session: SessionDep, store: StoreDep, _: Reader
                 ) -> FileResponse:
    if session.get(Artifact, sha256) is None or not store.exists(sha256):
        raise not_found("artifact", sha256)
    return FileResponse(store.path(sha256), media_type="application/octet-stream",
                        headers={"X-Content-SHA256": sha256})
