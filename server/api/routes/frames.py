"""The robots' live camera frames: a control process sends each camera's latest JPEG a few
times a second, the console shows it (server.frames: in memory, never stored)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, Response, status

from server.api.deps import (
    BrokerDep,
    ControlRole,
    FactoryDep,
    FramesDep,
    Reader,
    SettingsDep,
    not_found,
)
from server.api.routes.artifacts import check_content_type, check_length
from server.api.schemas import FrameOut
from server.frames import CAMERA, TooManyCameras, is_jpeg
from server.models import Robot

router = APIRouter(tags=["robots"])
Camera = Annotated[str, Path(pattern=CAMERA.pattern, description="the camera's name")]
JPEG = "image/jpeg"


def _known(factory: FactoryDep, robot_id: str) -> None:
    with factory() as session:
        if session.get(Robot, robot_id) is None:
            raise not_found("robot", robot_id)


@router.put("/robots/{robot_id}/frames/{camera}", status_code=status.HTTP_204_NO_CONTENT,
            summary="the camera's latest frame (a JPEG, a few a second), shown live; kept "
                    "in memory until the next, never stored",
            responses={204: {"description": "shown"}},
            openapi_extra={"requestBody": {"required": True, "content": {
                JPEG: {"schema": {"type": "string", "format": "binary"}}}}})
async def put_frame(robot_id: str, camera: Camera, request: Request, factory: FactoryDep,
                    frames: FramesDep, settings: SettingsDep, broker: BrokerDep,
                    _: ControlRole) -> Response:
    check_content_type(request, (JPEG,))
    limit = settings.max_frame_bytes
    check_length(request, limit)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE,
                                f"a frame is at most {limit} bytes")
    if not is_jpeg(bytes(body)):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            "the body is not a whole JPEG image (no start or end marker)")
    _known(factory, robot_id)
    try:
        frame = frames.put(robot_id, camera, bytes(body))
    except TooManyCameras as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    broker.publish("frame", {"robot_id": robot_id, "camera": camera, "seq": frame.seq,
                             "at": frame.at.isoformat()})
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/robots/{robot_id}/frames", summary="the cameras with a live frame")
def list_frames(robot_id: str, factory: FactoryDep, frames: FramesDep, _: Reader
                ) -> list[FrameOut]:
    _known(factory, robot_id)
    return [FrameOut(camera=name, seq=f.seq, at=f.at, size=len(f.jpeg))
            for name, f in sorted(frames.cameras(robot_id).items())]


@router.get("/robots/{robot_id}/frames/{camera}", response_class=Response,
            summary="the camera's latest frame",
            responses={200: {"content": {JPEG: {"schema": {"type": "string",
                                                           "format": "binary"}}}}})
def get_frame(robot_id: str, camera: Camera, factory: FactoryDep, frames: FramesDep,
              _: Reader) -> Response:
    _known(factory, robot_id)
    frame = frames.get(robot_id, camera)
    if frame is None:
        raise not_found("frame of camera", camera)
    return Response(frame.jpeg, media_type=JPEG, headers={
        "Cache-Control": "no-store", "X-Frame-Seq": str(frame.seq),
        "X-Frame-Time": frame.at.isoformat()})
