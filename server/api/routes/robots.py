"""The control-process protocol: register, heartbeat with state, fetch commands; and the
operator's commands to a robot (the only way the API moves one)."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, Response, status
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from contract import view_token
from server import round_driver
from server.api.deps import (
    BrokerDep,
    ControlRole,
    FactoryDep,
    HintsDep,
    LiveDep,
    OperatorRole,
    Reader,
    SessionDep,
    SettingsDep,
    WriteSessionDep,
    conflict,
    not_found,
    unknown_reference,
)
from server.api.schemas import (
    CommandCreate,
    CommandOut,
    RobotOut,
    RobotRegister,
    RobotRegistered,
    RobotState,
    ViewTokenOut,
)
from server.db import writing
from server.live import LiveRobots
from server.models import (
    CommandKind,
    CommandStatus,
    Episode,
    Robot,
    RobotCommand,
    TeachingSession,
    utcnow,
)

router = APIRouter(tags=["robots"])


def _robot(session: SessionDep, robot_id: str) -> Robot:
    row = session.get(Robot, robot_id)
    if row is None:
        raise not_found("robot", robot_id)
    return row


@router.post("/robots", summary="register a control process; idempotent by name")
def register(body: RobotRegister, session: WriteSessionDep, _: ControlRole, live: LiveDep
             ) -> RobotRegistered:
    row = session.scalar(select(Robot).where(Robot.name == body.name))
    if row is None:
        row = Robot(name=body.name, backend=body.backend)
        session.add(row)
    row.backend, row.task = body.backend, body.task
    if row.view_key is None:
        row.view_key = view_token.new_key()
    session.commit()
    live.remember(row)
    return RobotRegistered(**RobotOut.model_validate(row).model_dump(), view_key=row.view_key)


@router.post("/robots/{robot_id}/view-token",
             summary="a short-lived login for the robot's 3D view, for this operator",
             responses={409: {"description": "the robot has not registered since the "
                                             "server began issuing view logins"}})
def view_login(robot_id: str, session: SessionDep, who: OperatorRole,
               settings: SettingsDep) -> ViewTokenOut:
    row = _robot(session, robot_id)
    if row.view_key is None:
        raise conflict(f"robot {row.name} has no view key yet: restart its control process, "
                       "which registers it again")
    expires = utcnow() + timedelta(seconds=settings.view_token_seconds)
    token = view_token.issue(row.view_key, view_token.ViewGrant(
        row.id, who.name, expires.timestamp()))
    return ViewTokenOut(token=token, operator=who.name, expires_at=expires)


@router.get("/robots")
def list_robots(session: SessionDep, _: Reader, live: LiveDep) -> list[RobotOut]:
    return [_with_live(live, r) for r in session.scalars(select(Robot).order_by(Robot.name))]


@router.get("/robots/{robot_id}")
def get_robot(robot_id: str, session: SessionDep, _: Reader, live: LiveDep) -> RobotOut:
    return _with_live(live, _robot(session, robot_id))


def _with_live(live: LiveRobots, row: Robot) -> RobotOut:
    """The row, with the latest report this process holds where the row has not caught up
    with it (reports are written within a second)."""
    return RobotOut(**live.overlay(RobotOut.model_validate(row).model_dump()))


@router.post("/robots/{robot_id}/heartbeat", summary="report liveness and current state",
             response_model=RobotOut)
async def heartbeat(robot_id: str, body: RobotState, _: ControlRole, live: LiveDep,
                    broker: BrokerDep) -> Response:
    return Response(await _report(robot_id, body, live, broker), media_type="application/json")


async def _report(robot_id: str, body: RobotState, live: LiveRobots, broker: BrokerDep
                  ) -> str:
    """Takes a state report; the robot as readers now see it, as JSON. In memory, on the
    event loop; written to the database within a second (server.live)."""
    state = body.model_dump()
    view = live.report(robot_id, state)
    if view is None:  # not in memory yet (or its row was deleted): the database decides
        if not await run_in_threadpool(live.load, robot_id):
            raise not_found("robot", robot_id)
        view = live.report(robot_id, state)
        if view is None:  # deleted between the load and the report
            raise not_found("robot", robot_id)
    out = RobotOut(**view)
    text = out.model_dump_json()
    broker.publish("robot", out, text=text)  # serialised once: the answer and the event
    return text


@router.post("/robots/{robot_id}/commands", status_code=status.HTTP_201_CREATED,
             responses={409: {"description": "the session or episode named does not exist, "
                                             "or is for another task than the robot runs"}})
def issue_command(robot_id: str, body: CommandCreate, session: WriteSessionDep,
                  who: OperatorRole, broker: BrokerDep) -> CommandOut:
    robot = _robot(session, robot_id)
    if body.kind is CommandKind.START_EPISODE:
        _check_task(session, robot, body.payload.get("session_id"))
    elif body.kind is CommandKind.REPLAY_EPISODE:
        _check_replay(session, robot, str(body.payload["episode_id"]))
    row = RobotCommand(robot_id=robot_id, kind=body.kind, payload=body.payload,
                       issued_by=who.name)
    session.add(row)
    session.commit()
    out = CommandOut.model_validate(row)
    broker.publish("command", out.model_dump(mode="json"))
    return out


def _check_task(session: SessionDep, robot: Robot, session_id: object) -> None:
    if not isinstance(session_id, str):
        return  # an episode outside any session (the robot's own test runs)
    teaching = session.get(TeachingSession, session_id)
    if teaching is None:
        raise unknown_reference("session", session_id)
    round_driver.check_task(robot, teaching)


def _check_replay(session: SessionDep, robot: Robot, episode_id: str) -> None:
    """A replay names a stored episode (CommandCreate checks it names one) of the task the
    robot runs (another task's robot may be another build, whose joints the recording does
    not fit)."""
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise unknown_reference("episode", episode_id)
    if robot.task is not None and episode.task != robot.task:
        raise conflict(f"episode {episode_id} is of task {episode.task!r}, but robot "
                       f"{robot.name} runs {robot.task!r}: replay it on a robot that runs "
                       f"{episode.task!r}")


@router.post("/robots/{robot_id}/commands/next",
             summary="take the pending commands, oldest first; each is delivered once",
             description="With a state report as its body, the poll is also the robot's "
                         "heartbeat (as `POST /robots/{robot_id}/heartbeat`): a robot "
                         "that reports as often as it polls sends one request, not two.")
async def take_commands(robot_id: str, _: ControlRole, live: LiveDep, hints: HintsDep,
                        factory: FactoryDep, broker: BrokerDep,
                        body: RobotState | None = None) -> list[CommandOut]:
    if body is not None:
        await _report(robot_id, body, live, broker)
    # Most polls find nothing: those answer from memory (server.live.CommandHints).
    if live.known(robot_id) and not hints.must_look(robot_id):
        return []
    return await run_in_threadpool(_take_commands, factory, robot_id)


def _take_commands(factory: FactoryDep, robot_id: str) -> list[CommandOut]:
    with writing(factory) as session:
        return _take(session, robot_id)


def _take(session: Session, robot_id: str) -> list[CommandOut]:
    _robot(session, robot_id)
    rows = session.scalars(select(RobotCommand)
                           .where(RobotCommand.robot_id == robot_id,
                                  RobotCommand.status == CommandStatus.PENDING)
                           .order_by(RobotCommand.created_at, RobotCommand.id)
                           .with_for_update()).all()
    now = utcnow()
    for row in rows:
        row.status, row.delivered_at = CommandStatus.DELIVERED, now
    session.commit()
    return [CommandOut.model_validate(r) for r in rows]


@router.get("/robots/{robot_id}/commands", summary="command history, newest first")
def list_commands(robot_id: str, session: SessionDep, _: Reader) -> list[CommandOut]:
    _robot(session, robot_id)
    rows = session.scalars(select(RobotCommand).where(RobotCommand.robot_id == robot_id)
                           .order_by(RobotCommand.created_at.desc()).limit(1000))
    return [CommandOut.model_validate(r) for r in rows]
