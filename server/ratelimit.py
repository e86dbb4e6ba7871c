"""Failed-login limiting: an address that presented too many unknown tokens gets 429 for
its unknown tokens a while.

Pure logic (the caller passes the clock). Tokens carry 256 random bits, so the limit is not
what keeps them secret; it makes a guessing attempt visible (429s in the log) and slows a
misconfigured client down. A valid token is never refused (the caller looks it up first):
everything on the robot's computer, and everyone behind one proxy, talks from one address,
and a lock-out must not cut the control process or a colleague off because someone mistyped
a token, nor let anyone who can guess badly lock the lab out on purpose.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass, field


@dataclass
class _Address:
    failures: deque[float] = field(default_factory=deque)


class LoginLimiter:
    """At most ``max_failures`` unknown tokens per ``window_s`` seconds from one address."""

    def __init__(self, max_failures: int, window_s: float, max_addresses: int = 10_000
                 ) -> None:
        if max_failures < 1 or window_s <= 0:
            raise ValueError("max_failures must be ≥ 1 and window_s > 0")
        self.max_failures = max_failures
        self.window_s = window_s
        self._max_addresses = max_addresses
        self._addresses: OrderedDict[str, _Address] = OrderedDict()
        self._lock = threading.Lock()  # the server's routes call in from a thread pool

    def retry_after(self, address: str, now: float) -> float:
        """Seconds until an unknown token from ``address`` is answered 401 again rather
        than 429; 0 when it is now."""
        with self._lock:
            return self._retry_after(address, now)

    def _retry_after(self, address: str, now: float) -> float:
        entry = self._addresses.get(address)
        if entry is None:
            return 0.0
        self._expire(entry, now)
        if len(entry.failures) < self.max_failures:
            return 0.0
        # Locked out until enough of the window's failures have aged out.
        oldest_that_counts = entry.failures[len(entry.failures) - self.max_failures]
        # Still inside the window (it survived _expire), so the wait is positive even where
        # the subtraction rounds to zero.
        return max(oldest_that_counts + self.window_s - now, 1e-6)

    def failed(self, address: str, now: float) -> None:
        with self._lock:
            entry = self._entry(address)
            self._expire(entry, now)
            entry.failures.append(now)
            # Only the last max_failures matter for the lock-out; older ones can go.
            while len(entry.failures) > self.max_failures:
                entry.failures.popleft()

    def _entry(self, address: str) -> _Address:
        entry = self._addresses.get(address)
        if entry is None:
            entry = self._addresses[address] = _Address()
            while len(self._addresses) > self._max_addresses:  # bounded memory under a flood
                self._addresses.popitem(last=False)
        self._addresses.move_to_end(address)
        return entry

    def _expire(self, entry: _Address, now: float) -> None:
        while entry.failures and entry.failures[0] <= now - self.window_s:
            entry.failures.popleft()


def retry_after_header(seconds: float) -> str:
    return str(max(1, math.ceil(seconds)))
