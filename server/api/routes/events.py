from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import StreamingResponse

from server.api.deps import BrokerDep, StreamReader

router = APIRouter(tags=["events"])


@router.get("/events", response_class=StreamingResponse,
            summary="server-sent events: robot, job, episode, round, statistics, lagged",
            responses={200: {"content": {"text/event-stream": {}}}})
async def events(broker: BrokerDep, _: StreamReader) -> StreamingResponse:
    return StreamingResponse(broker.stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
