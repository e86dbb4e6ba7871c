"""Live events for the console: a broker with one bounded queue per subscriber. Publishing
never waits: a subscriber whose queue is full loses its oldest events and is told how
many, so a slow browser costs nothing to anyone else."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any


@dataclass(eq=False)  # identity: each one is a set member
class Subscriber:
    queue: asyncio.Queue[tuple[str, Any]]
    dropped: int = 0


@dataclass
class Broker:
    queue_size: int
    subscribers: set[Subscriber] = field(default_factory=set)
    loop: asyncio.AbstractEventLoop | None = None

    def publish(self, kind: str, data: Any) -> None:
        """Safe from any thread (sync routes run in a thread pool)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._deliver(kind, data)
        else:
            loop.call_soon_threadsafe(self._deliver, kind, data)

    def _deliver(self, kind: str, data: Any) -> None:
        for sub in self.subscribers:
            if sub.queue.full():
                sub.queue.get_nowait()
                sub.dropped += 1
            sub.queue.put_nowait((kind, data))

    async def stream(self, keepalive_s: float = 15.0) -> AsyncIterator[str]:
        """Server-sent event frames for one subscriber until the client goes away."""
        sub = Subscriber(asyncio.Queue(self.queue_size))
        self.subscribers.add(sub)
        try:
            yield "retry: 2000\n\n"
            while True:
                try:
                    kind, data = await asyncio.wait_for(sub.queue.get(), keepalive_s)
                except TimeoutError:
                    yield ": keepalive\n\n"
                    continue
                if sub.dropped:
                    yield frame("lagged", {"dropped": sub.dropped})
                    sub.dropped = 0
                yield frame(kind, data)
        finally:
            self.subscribers.discard(sub)


def frame(kind: str, data: Any) -> str:
    return f"event: {kind}\ndata: {json.dumps(data, default=str, separators=(',', ':'))}\n\n"
