"""Episodes on the server's command: the control process waits for a `start_episode`
command, runs the episode under its session and round, hands the recording to the link for
upload, and reports the robot's state at the policy rate (and, while held between
episodes, whenever it changes)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from control.core.controller import ControlCore
from control.core.safety import Fault
from control.link.outage import CommsWatch
from control.link.server import RobotStatus, ServerLink
from control.session.config import PolicyLoadError, RobotInSafe
from control.tasks.evaluation import EpisodeResult

if TYPE_CHECKING:
    from control.session.session import ControlSession


def serve(session: ControlSession, link: ServerLink, stop: threading.Event,
          first_seed: int = 0) -> list[EpisodeResult]:
    out: list[EpisodeResult] = []
    session.on_saved = link.submit_episode
    watch = CommsWatch(link.config.comms_timeout, session.config.operator == "server")
    session.on_status = lambda core, t: _report(link, core, t, watch, session.viser_url,
                                                session.episode_id, session.loop.stats.rate())
    session.holding.on_status = _IdleReport(link, session.viser_url, session.loop.stats.rate)
    link.status = RobotStatus(viser_url=session.viser_url)  # idle until the first command
    session.frame_feed = link.frames  # the wrist cameras, live to the console
    try:
        _serve_until(session, link, stop, first_seed, out)
    finally:
        session.frame_feed = None
    return out


def _serve_until(session: ControlSession, link: ServerLink, stop: threading.Event,
                 seed: int, out: list[EpisodeResult]) -> None:
    while not stop.is_set():
        if session.holding.needed:
            # The motors need commands all the time: hold the robot while waiting.
            session.hold(lambda: stop.is_set() or not link.starts.empty())
        try:
            request = link.starts.get(timeout=0.1)
        except queue.Empty:
            continue
        try:
            out.append(session.episode(seed, request))
            seed += 1
            # Between episodes the robot idles: say so, not the last episode's mode.
            link.status = RobotStatus(alerts=link.status.alerts, viser_url=session.viser_url)
            if session.view is not None:
                session.view.say("**IDLE** · waiting for the next episode")
                session.view.show_proposal(False)
        except RobotInSafe as exc:
            link.refuse(f"start_episode refused: {exc}", mode="safe")
        except PolicyLoadError as exc:
            # Not run at all rather than run with another policy than the one it names.
            link.refuse(f"start_episode refused: {exc}")
        # Starts that came meanwhile (a double click, Start pressed again during the
        # episode) are not run after it: the robot would set off with nobody expecting.
        while True:
            try:
                link.starts.get_nowait()
            except queue.Empty:
                break
            link.refuse("start_episode ignored: it came while an episode was running or "
                        "being set up; start again")


class _IdleReport:
    """What the held robot tells the console between episodes: its mode, and the alerts it
    raised since (an e-stop, a reset, a fault), on top of what the console was told last,
    so that the last episode's alerts and a refused command stay in view. Said only when
    something changed: the hold runs at the joint rate. No comms watch here: a robot held
    still has nothing for it to stop."""

    def __init__(self, link: ServerLink, viser_url: str | None,
                 loop_hz: Callable[[], float]) -> None:
        self._link, self._viser_url, self._loop_hz = link, viser_url, loop_hz
        self._core: ControlCore | None = None
        self._said = 0  # of the core's alerts

    def __call__(self, core: ControlCore) -> None:
        if core is not self._core:
            # A new hold's own alerts restate how the episode ended, which it reported.
            self._core, self._said = core, len(core.alerts)
        status, mode = self._link.status, core.mode.name.lower()
        new = core.alerts[self._said:]
        if not new and status.mode == mode:
            return
        self._said = len(core.alerts)
        self._link.status = RobotStatus(
            mode, core.modes.source.name.lower(), None, self._loop_hz() or None,
            (*status.alerts, *(f"{a.kind}: {a.message}" for a in new))[-20:], self._viser_url)


def _report(link: ServerLink, core: ControlCore, t: float, watch: CommsWatch,
            viser_url: str | None, episode_id: str | None, loop_hz: float) -> None:
    lost = link.unreachable_for()
    action = watch.check(lost, core.mode)
    if action == "fault":
        core.fault(t, Fault("comms", "server", f"no answer for {lost:.1f} s: the console "
                                               "can no longer take over or stop the robot"))
    elif action == "alert":
        core.alert(t, "comms", f"server unreachable for {lost:.1f} s: recording goes on, "
                               "uploads wait in the outbox")
    link.status = RobotStatus(core.mode.name.lower(), core.modes.source.name.lower(),
                              episode_id, loop_hz or None,
                              tuple(f"{a.kind}: {a.message}" for a in core.alerts[-5:]),
                              viser_url)
