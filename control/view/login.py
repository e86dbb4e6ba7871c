"""Who may act in the 3D view: an operator the console logged in, for one connection.

The console asks the server for a short-lived view token (POST /robots/{id}/view-token)
and opens the view with its websocket at ``/login/<token>``; the view checks the token
with the key the robot got when it registered (contract.view_token), offline. A browser
that connects without one, or with a bad one, watches: every action but the E-stop is
refused. The E-stop stays open to anyone who can see the robot.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from contract.view_token import ViewTokenError, verify

LOGIN_PATH = "/login/"

# The robot's id and view key on the server, once registered; None before.
Credentials = Callable[[], tuple[str, str] | None]


class ViewLogin:
    def __init__(self, credentials: Credentials, clock: Callable[[], float] = time.time,
                 why_none: str = "the robot has not registered with the server yet") -> None:
        self.credentials = credentials
        self.clock = clock
        self.why_none = why_none  # said when there is nothing to check a token with

    def check(self, path: str | None) -> str:
        """The operator a connection's websocket path logs in; ViewTokenError says why
        not."""
        if not path or not path.startswith(LOGIN_PATH):
            raise ViewTokenError("no operator login: open the 3D view from the console")
        found = self.credentials()
        if found is None:
            raise ViewTokenError(self.why_none)
        robot_id, key = found
        return verify(key, robot_id, path[len(LOGIN_PATH):].rstrip("/"), self.clock()).operator


def nobody(why: str) -> ViewLogin:
    """A login nothing passes: a view served off loopback with no server to issue tokens."""
    return ViewLogin(lambda: None, why_none=why)


class ViewGate:
    """Which of the view's connections may act: those that logged in when they connected
    (a login lasts as long as its connection). Without a login to check (``login`` None:
    a view on loopback with no server) everyone may. Pure: the view feeds it connections
    and asks it about each action."""

    def __init__(self, login: ViewLogin | None) -> None:
        self.login = login
        self.operators: dict[int, str] = {}  # connection id -> operator logged in

    def connect(self, client_id: int, path: str | None) -> str | None:
        """Logs the connection in if its path carries a valid token; what to tell a
        connection that may not act, and why (None: it may)."""
        if self.login is None:
            return None
        try:
            self.operators[client_id] = self.login.check(path)
        except ViewTokenError as e:
            return f"watching only ({e}); the E-stop works for anyone"
        return None

    def disconnect(self, client_id: int) -> None:
        self.operators.pop(client_id, None)

    def may_act(self, client_id: int | None, estop: bool = False) -> bool:
        return estop or self.login is None or (client_id is not None
                                               and client_id in self.operators)
