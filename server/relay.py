"""Live events across server processes, through PostgreSQL's LISTEN/NOTIFY.

Several server processes behind one address (uvicorn workers, or hosts) share one
PostgreSQL; a console's event stream is held by one of them, while the robot, worker or
operator whose request made an event may talk to another. So every process sends what its
broker publishes to one channel and hands on to its own broker what the others sent
(``Broker.deliver_remote``): their viewers see it, and their listeners hear it (a command
published by another process marks its robot's polls here, server.live.CommandHints).

Events stay what they are in one process: live, not durable. A NOTIFY that cannot be sent
(the database away) is dropped with a warning, and the viewers of the other processes
learn of it as "lagged", which makes a console read everything again. PostgreSQL refuses
payloads of 8000 bytes or more: such an event reaches the other processes as "lagged" too.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import uuid
from collections.abc import Callable

import psycopg
from sqlalchemy.engine import make_url

log = logging.getLogger("robocopilot.server")

CHANNEL = "robocopilot_events"
MAX_PAYLOAD = 7900  # bytes; PostgreSQL's limit is 8000, less a margin
LAGGED = json.dumps({"dropped": 1})


def conninfo(sqlalchemy_url: str) -> str:
    """psycopg's connection string for the server's SQLAlchemy URL."""
    return make_url(sqlalchemy_url).set(drivername="postgresql").render_as_string(
        hide_password=False)


def encode(origin: str, kind: str, text: str) -> str:
    payload = f"{origin} {kind} {text}"
    if len(payload.encode()) > MAX_PAYLOAD:
        return f"{origin} lagged {LAGGED}"
    return payload


def decode(payload: str) -> tuple[str, str, str]:
    """(origin, kind, JSON text) of a notification."""
    origin, kind, text = payload.split(" ", 2)
    return origin, kind, text


class PgRelay:
    """Two threads, each with a connection of its own: one sends the broker's events as
    NOTIFYs, batched in one transaction per round trip; one LISTENs and delivers the
    other processes' events to ``deliver`` (its own are skipped by their origin)."""

    def __init__(self, url: str, deliver: Callable[[str, str], None],
                 backlog: int = 10_000) -> None:
        self.conninfo, self.deliver = conninfo(url), deliver
        self.origin = uuid.uuid4().hex
        self._outbox: queue.Queue[tuple[str, str]] = queue.Queue(backlog)
        self._stop = threading.Event()
        self.listening = threading.Event()  # set once LISTEN is in force
        self._threads = [threading.Thread(target=self._send_loop, name="relay-send",
                                          daemon=True),
                         threading.Thread(target=self._listen_loop, name="relay-listen",
                                          daemon=True)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)

    def send(self, kind: str, text: str) -> None:
        """From any thread; never waits. A full backlog (the database away for long)
        loses the event, as a slow viewer's queue does."""
        try:
            self._outbox.put_nowait((kind, text))
        except queue.Full:
            log.warning("event relay backlog full: a %s event is not relayed", kind)

    def _send_loop(self) -> None:
        conn: psycopg.Connection | None = None
        while not self._stop.is_set():
            try:
                batch = [self._outbox.get(timeout=0.2)]
            except queue.Empty:
                continue
            while len(batch) < 500:
                try:
                    batch.append(self._outbox.get_nowait())
                except queue.Empty:
                    break
            try:
                if conn is None or conn.closed:
                    conn = psycopg.connect(self.conninfo, autocommit=True)
                with conn.transaction(), conn.cursor() as cur:
                    cur.executemany("SELECT pg_notify(%s, %s)",
                                    [(CHANNEL, encode(self.origin, k, t)) for k, t in batch])
            except psycopg.Error as e:
                log.warning("%d events not relayed to the other server processes: %s",
                            len(batch), e)
                conn = None
                self._stop.wait(1.0)
        if conn is not None:
            conn.close()

    def _listen_loop(self) -> None:
        while not self._stop.is_set():
            try:
                with psycopg.connect(self.conninfo, autocommit=True) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.listening.set()
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=0.5):
                            origin, kind, text = decode(note.payload)
                            if origin != self.origin:
                                self.deliver(kind, text)
            except psycopg.Error as e:
                self.listening.clear()
                log.warning("not hearing the other server processes' events: %s", e)
                # What they sent meanwhile is lost: our viewers read everything again.
                self.deliver("lagged", LAGGED)
                self._stop.wait(1.0)
