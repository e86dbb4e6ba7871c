"""Live events for the console: a broker with one bounded queue per subscriber. Publishing
never waits: a subscriber whose queue is full loses its oldest events and is told how
many, so a slow browser costs nothing to anyone else. An event is serialised once, when it
is published, whatever the number of subscribers (a fleet's robot states arrive hundreds
a second)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

COALESCE = 64  # events at most in one write to a subscriber
# An unknown token presented (its address): for the login limiters of every server
# process, never for viewers. Kinds beginning with "_" are the server's own.
LOGIN_FAILURE = "_login_failure"


def internal(kind: str) -> bool:
    return kind.startswith("_")


@dataclass(eq=False)  # identity: each one is a set member
class Subscriber:
    queue: asyncio.Queue[str]  # frames, ready to send
    dropped: int = 0


@dataclass
class Broker:
    queue_size: int
    subscribers: set[Subscriber] = field(default_factory=set)
    loop: asyncio.AbstractEventLoop | None = None
    # Told each event of a kind as it is published, in the publisher's thread: what in
    # this process follows from it (a command published marks its robot's polls).
    listeners: dict[str, list[Callable[[Any], None]]] = field(default_factory=dict)
    # Sends each event to the other server processes (server.relay), as JSON text.
    relay: Callable[[str, str], None] | None = None

    def listen(self, kind: str, listener: Callable[[Any], None]) -> None:
        self.listeners.setdefault(kind, []).append(listener)

    def publish(self, kind: str, data: Any, text: str | None = None) -> None:
        """Safe from any thread (sync routes run in a thread pool). ``text``: ``data``
        already as JSON, when the publisher has it (then ``data`` goes to the listeners
        alone, as it is)."""
        for listener in self.listeners.get(kind, ()):
            listener(data)
        if not self.subscribers and self.relay is None:
            return
        if text is None:
            text = json.dumps(data, default=str, separators=(",", ":"))
        if not internal(kind):
            self._to_subscribers(frame_text(kind, text))
        if self.relay is not None:
            self.relay(kind, text)

    def deliver_remote(self, kind: str, text: str) -> None:
        """An event another server process published (server.relay), from any thread:
        to this process's listeners and viewers, as if published here."""
        listeners = self.listeners.get(kind, ())
        if listeners:
            data = json.loads(text)
            for listener in listeners:
                listener(data)
        if not internal(kind):
            self._to_subscribers(frame_text(kind, text))

    def _to_subscribers(self, event: str) -> None:
        loop = self.loop
        if loop is None or loop.is_closed() or not self.subscribers:
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._deliver(event)
        else:
            loop.call_soon_threadsafe(self._deliver, event)

    def _deliver(self, event: str) -> None:
        for sub in self.subscribers:
            if sub.queue.full():
                sub.queue.get_nowait()
                sub.dropped += 1
            sub.queue.put_nowait(event)

    async def stream(self, keepalive_s: float = 15.0) -> AsyncIterator[str]:
        """Server-sent event frames for one subscriber until the client goes away."""
        sub = Subscriber(asyncio.Queue(self.queue_size))
        self.subscribers.add(sub)
        try:
            yield "retry: 2000\n\n"
            while True:
                try:
                    events = [await asyncio.wait_for(sub.queue.get(), keepalive_s)]
                except TimeoutError:
                    yield ": keepalive\n\n"
                    continue
                # Whatever else waits goes in the same write: under load a write per event
                # costs more than the events themselves, and the stream falls behind.
                while not sub.queue.empty() and len(events) < COALESCE:
                    events.append(sub.queue.get_nowait())
                if sub.dropped:
                    events.insert(0, frame("lagged", {"dropped": sub.dropped}))
                    sub.dropped = 0
                yield "".join(events)
        finally:
            self.subscribers.discard(sub)


def frame(kind: str, data: Any) -> str:
    return frame_text(kind, json.dumps(data, default=str, separators=(",", ":")))


def frame_text(kind: str, text: str) -> str:
    """``text``: one line of JSON."""
    return f"event: {kind}\ndata: {text}\n\n"
