"""Teaching sessions, their rounds, statistics and the stopping recommendation."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import APIRouter, status
from sqlalchemy import func, select

from server import round_driver, statistics, stopping
from server.api.deps import (
    NAMES_RESOURCES,
    BrokerDep,
    OperatorRole,
    Reader,
    SessionDep,
    SettingsDep,
    WriteSessionDep,
    conflict,
    not_found,
    unknown_reference,
    unprocessable,
)
from server.api.schemas import (
    CommandOut,
    JobOut,
    Out,
    RateOut,
    RecommendationOut,
    RoundCreate,
    RoundOut,
    RoundStats,
    SessionCreate,
    SessionOut,
    SessionStats,
    SessionUpdate,
    StatsOut,
)
from server.models import Episode, Policy, Robot, Round, TeachingSession
from server.rounds import TrainingPlan, plan_record

router = APIRouter(tags=["sessions"])


def _session(session: SessionDep, session_id: str) -> TeachingSession:
    row = session.get(TeachingSession, session_id)
    if row is None:
        raise not_found("session", session_id)
    return row


def _plan(plan: TrainingPlan, settings: SettingsDep) -> dict[str, object]:
    """The plan as stored, with its preset's settings (or 422 for a preset the server does
    not offer)."""
    preset = settings.presets.get(plan.preset)
    if preset is None:
        raise unprocessable(f"unknown training preset {plan.preset!r}: choose one of "
                            f"{sorted(settings.presets)} (GET /training/presets)")
    return plan_record(plan, preset)


@router.post("/sessions", status_code=status.HTTP_201_CREATED)
def create_session(body: SessionCreate, session: WriteSessionDep, who: OperatorRole,
                   broker: BrokerDep, settings: SettingsDep) -> SessionOut:
    row = TeachingSession(name=body.name, task=body.task, settings=body.settings,
                          stopping_rule=body.stopping_rule.model_dump(),
                          training=_plan(body.training, settings) if body.training else None,
                          created_by=who.name)
    session.add(row)
    session.commit()
    out = SessionOut.model_validate(row)
    broker.publish("session", out.model_dump(mode="json"))
    return out


@router.get("/sessions")
def list_sessions(session: SessionDep, _: Reader) -> list[SessionOut]:
    rows = session.scalars(select(TeachingSession).order_by(TeachingSession.created_at))
    return [SessionOut.model_validate(r) for r in rows]


@router.get("/sessions/{session_id}")
def get_session(session_id: str, session: SessionDep, _: Reader) -> SessionOut:
    return SessionOut.model_validate(_session(session, session_id))


@router.patch("/sessions/{session_id}")
def update_session(session_id: str, body: SessionUpdate, session: WriteSessionDep,
                   _: OperatorRole, settings: SettingsDep) -> SessionOut:
    row = _session(session, session_id)
    if body.name is not None:
        row.name = body.name
    if body.settings is not None:
        row.settings = body.settings
    if body.stopping_rule is not None:
        row.stopping_rule = body.stopping_rule.model_dump()
    if body.training is not None:
        row.training = _plan(body.training, settings)
    session.commit()
    return SessionOut.model_validate(row)


@router.post("/sessions/{session_id}/rounds", status_code=status.HTTP_201_CREATED,
             responses=NAMES_RESOURCES)
def create_round(session_id: str, body: RoundCreate, session: WriteSessionDep,
                 who: OperatorRole, broker: BrokerDep) -> RoundOut:
    """A round; given ``episodes`` and ``robot_id``, it runs them one after another and
    closes (server.rounds), its first episode started now."""
    teaching = _session(session, session_id)
    if body.policy_id is not None and session.get(Policy, body.policy_id) is None:
        raise unknown_reference("policy", body.policy_id)
    if body.robot_id is not None:
        robot = session.get(Robot, body.robot_id)
        if robot is None:
            raise unknown_reference("robot", body.robot_id)
        round_driver.check_task(robot, teaching)
    last = session.scalar(select(func.max(Round.index)).where(Round.session_id == session_id))
    row = Round(session_id=session_id, index=0 if last is None else last + 1, kind=body.kind,
                policy_id=body.policy_id, target_episodes=body.episodes,
                robot_id=body.robot_id, created_by=who.name)
    session.add(row)
    session.flush()
    events = round_driver.advance(session, row.id, opened=True)
    session.commit()
    out = RoundOut.model_validate(row)
    broker.publish("round", out.model_dump(mode="json"))
    publish(broker, events)
    return out


def publish(broker: BrokerDep, events: list[round_driver.Event]) -> None:
    """The rounds' events, once committed, as the routes that make them publish them."""
    outs: dict[str, type[Out]] = {"round": RoundOut, "job": JobOut, "command": CommandOut}
    for kind, row in events:
        broker.publish(kind, outs[kind].model_validate(row).model_dump(mode="json"))


@router.get("/sessions/{session_id}/rounds")
def list_rounds(session_id: str, session: SessionDep, _: Reader) -> list[RoundOut]:
    _session(session, session_id)
    rows = session.scalars(select(Round).where(Round.session_id == session_id)
                           .order_by(Round.index))
    return [RoundOut.model_validate(r) for r in rows]


@router.post("/rounds/{round_id}/close")
def close_round(round_id: str, session: WriteSessionDep, _: OperatorRole,
                broker: BrokerDep) -> RoundOut:
    """Closes the round; with the session's training plan, its training is enqueued."""
    row = session.get(Round, round_id, with_for_update=True)
    if row is None:
        raise not_found("round", round_id)
    events = round_driver.close(session, row)
    session.commit()
    publish(broker, events)
    return RoundOut.model_validate(row)


@router.post("/rounds/{round_id}/next", responses={
    409: {"description": "the round is not waiting for the scene to be reset"}},
    summary="the operator has reset the scene: the round's next episode starts")
def next_episode(round_id: str, session: WriteSessionDep, who: OperatorRole,
                 broker: BrokerDep) -> RoundOut:
    """On a real robot, a round that runs itself waits after each episode until the
    operator says the scene is reset; this says so, and its next episode starts."""
    row = session.get(Round, round_id, with_for_update=True)
    if row is None:
        raise not_found("round", round_id)
    if not row.awaiting_reset:
        why = ("it is closed" if row.status == "closed" else
               "it is run by hand: start its episodes from the robot panel"
               if row.target_episodes is None else
               "its robot resets its own scene" if row.robot_id is None else
               "an episode is running or on its way")
        raise conflict(f"round {row.index} is not waiting for a reset: {why}")
    events = round_driver.advance(session, row.id, reset_confirmed=True, by=who.name)
    session.commit()
    publish(broker, events)
    return RoundOut.model_validate(row)


def _stats_out(stats: statistics.Stats) -> StatsOut:
    def rate(r: statistics.Rate) -> RateOut:
        return RateOut(successes=r.successes, n=r.n, value=r.value, low=r.low, high=r.high)

    data = asdict(stats)
    data.update(intervened=rate(stats.intervened), success=rate(stats.success),
                autonomous_success=rate(stats.autonomous_success),
                subtasks={k: rate(v) for k, v in stats.subtasks.items()})
    return StatsOut(**data)


def session_statistics(session: SessionDep, session_id: str) -> SessionStats:
    row = _session(session, session_id)
    rounds = session.scalars(select(Round).where(Round.session_id == session_id)
                             .order_by(Round.index)).all()
    columns = (Episode.round_id, Episode.num_steps, Episode.num_human_steps,
               Episode.interventions, Episode.success, Episode.subtasks, Episode.discarded)
    summaries = [
        statistics.EpisodeSummary(round_id=r, num_steps=n, num_human_steps=h,
                                  num_interventions=len(segs), success=ok, subtasks=sub,
                                  discarded=disc)
        for r, n, h, segs, ok, sub, disc in session.execute(
            select(*columns).where(Episode.session_id == session_id))]
    per_round = statistics.by_round(summaries, [r.id for r in rounds])
    # The stopping rule judges the rounds where a policy drove (DAgger rounds).
    judged = [per_round[r.id] for r in rounds if r.kind == "dagger"]
    rec = stopping.recommend(stopping.StoppingRule.model_validate(row.stopping_rule), judged)
    # Say which rounds: a banner "no round has 5 episodes" over 10 warm-up episodes reads
    # as a bug when it is the rule.
    warmups = sum(1 for r in rounds if r.kind != "dagger")
    scope = (f"judged on {len(judged)} DAgger round{'' if len(judged) == 1 else 's'}"
             + (f"; the {warmups} warm-up round{'' if warmups == 1 else 's'} of "
                "demonstrations not judged" if warmups else ""))
    return SessionStats(
        session=_stats_out(statistics.summarize(summaries)),
        rounds=[RoundStats(round_id=r.id, index=r.index, kind=r.kind,
                           stats=_stats_out(per_round[r.id])) for r in rounds],
        recommendation=RecommendationOut(stop=rec.stop, reason=f"{rec.reason} ({scope})",
                                         criterion=rec.criterion))


@router.get("/sessions/{session_id}/statistics",
            summary="per-session and per-round statistics and the stopping recommendation")
def get_statistics(session_id: str, session: SessionDep, _: Reader) -> SessionStats:
    return session_statistics(session, session_id)
