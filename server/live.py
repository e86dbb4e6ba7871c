"""The robots' live link in memory: each robot's latest state report, written to the
database behind the reports (write-behind), and which robots may have commands waiting.

A fleet's control processes each report their state ten times a second and poll for
commands as often (control.link.server). As a committed write per report and a locking
read per poll, that load alone saturated the server (issue #30: 25 reports/s achieved of
320 offered). The state a report carries is liveness, not a record: the next report
replaces it, so losing the last second of it in a crash loses nothing a lab keeps. So a
report updates memory and is answered at once; a flusher writes each robot's latest state
once a second (``LiveRobots.flush``), and readers see the memory's fresher copy. Commands
stay durable rows: a poll reads the database only when a command may be waiting for its
robot (``CommandHints``), which every command's publication says, or when the last look
is older than ``recheck`` (a command committed by another server process)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from server.db import writing
from server.models import Robot, utcnow

STATIC = ("id", "name", "backend", "task", "registered_at")


@dataclass
class _Live:
    static: dict[str, Any]  # the row's registration fields (STATIC)
    state: dict[str, Any]
    at: datetime | None  # the last report's time (last_heartbeat_at)
    version: int = 0  # reports taken; the flusher writes those it has not yet written
    written: int = 0


@dataclass
class LiveRobots:
    """Robots' latest reports, by id. ``report`` runs on the event loop (memory only);
    ``load`` and ``flush`` touch the database and run on the thread pool."""
    factory: sessionmaker[Session]
    clock: Callable[[], datetime] = utcnow
    _robots: dict[str, _Live] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def known(self, robot_id: str) -> bool:
        return robot_id in self._robots

    def load(self, robot_id: str) -> bool:
        """Reads the robot's row into memory; False when there is no such robot."""
        with self.factory() as session:
            row = session.get(Robot, robot_id)
            if row is None:
                return False
            self.remember(row)
        return True

    def remember(self, row: Robot) -> None:
        """The row as registered (at a load, or when a control process registers again):
        its registration fields replace memory's; a newer report there is kept."""
        with self._lock:
            live = self._robots.get(row.id)
            static = {k: getattr(row, k) for k in STATIC}
            if live is None:
                self._robots[row.id] = _Live(static, dict(row.state or {}),
                                             row.last_heartbeat_at)
            else:
                live.static = static

    def report(self, robot_id: str, state: dict[str, Any]) -> dict[str, Any] | None:
        """Takes a robot's report; what a reader now sees of it (RobotOut's fields), or
        None when memory does not hold the robot (never loaded, or dropped by a flush
        that found its row gone)."""
        with self._lock:
            live = self._robots.get(robot_id)
            if live is None:
                return None
            live.state, live.at = state, self.clock()
            live.version += 1
            return self._view(live)

    def view(self, robot_id: str) -> dict[str, Any] | None:
        live = self._robots.get(robot_id)
        return None if live is None else self._view(live)

    @staticmethod
    def _view(live: _Live) -> dict[str, Any]:
        return {**live.static, "last_heartbeat_at": live.at, "state": live.state}

    def overlay(self, out: dict[str, Any]) -> dict[str, Any]:
        """A robot read from the database, with memory's report where that is newer."""
        live = self._robots.get(out["id"])
        if live is None or live.at is None or (out["last_heartbeat_at"] is not None
                                               and out["last_heartbeat_at"] >= live.at):
            return out
        return {**out, "last_heartbeat_at": live.at, "state": live.state}

    def flush(self) -> int:
        """Writes every report not yet written, the latest of each robot, in one
        transaction; returns how many robots it wrote. A row another server process
        wrote with a newer report is left as it is. Reports that fail to be written are
        written by the next flush."""
        with self._lock:
            batch = [(rid, live.version, live.state, live.at)
                     for rid, live in self._robots.items() if live.version != live.written]
        if not batch:
            return 0
        with writing(self.factory) as session:
            for rid, _, state, at in batch:
                session.execute(update(Robot).where(
                    Robot.id == rid, or_(Robot.last_heartbeat_at.is_(None),
                                         Robot.last_heartbeat_at < at))
                    .values(state=state, last_heartbeat_at=at))
            # Registration fields another process may have changed (a robot registered
            # again with another task), read back in the same round.
            rows = session.scalars(select(Robot).where(Robot.id.in_([b[0] for b in batch])))
            fresh = {row.id: {k: getattr(row, k) for k in STATIC} for row in rows}
            session.commit()
        with self._lock:
            for rid, version, _, _ in batch:
                live = self._robots.get(rid)
                if live is None:
                    continue
                live.written = max(live.written, version)
                if rid in fresh:
                    live.static = fresh[rid]
                else:  # gone from the database
                    del self._robots[rid]
        return len(batch)


@dataclass
class CommandHints:
    """Which robots' command polls must read the database. A command committed through
    this process marks its robot (``issued``: the broker's "command" events); a poll
    that finds no mark and looked less than ``recheck`` seconds ago answers "none" from
    memory."""
    recheck: float
    clock: Callable[[], float] = time.monotonic
    _marked: set[str] = field(default_factory=set)
    _looked: dict[str, float] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def issued(self, robot_id: str) -> None:
        with self._lock:
            self._marked.add(robot_id)

    def must_look(self, robot_id: str) -> bool:
        """Whether this poll reads the database; if so, the mark is taken now, before the
        read, so that a command committed meanwhile marks the robot again."""
        now = self.clock()
        with self._lock:
            if robot_id not in self._marked and now - self._looked.get(robot_id, -1e18) < \
                    self.recheck:
                return False
            self._marked.discard(robot_id)
            self._looked[robot_id] = now
            return True
