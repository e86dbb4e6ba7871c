"""Short-lived operator logins for a robot's 3D view.

The Viser view's buttons move the robot, and its port is reachable by anyone on the lab's
network, so its actions need an operator. The server issues a token to an operator's
console for one robot; the console opens the view with it; the control process checks it
without asking the server (the view works while the link is down), with a key the server
gave it when it registered. A token says which robot, which operator and until when, and
is signed with HMAC-SHA256 under that robot's key: another robot's token, an altered one
and an expired one are all refused. Pure: no clock, no I/O.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import secrets
from dataclasses import dataclass

PREFIX = "rcv1"
KEY_BYTES = 32


class ViewTokenError(ValueError):
    """A token that grants nothing; the message says why."""


@dataclass(frozen=True)
class ViewGrant:
    robot_id: str
    operator: str
    expires_at: float  # Unix time


def new_key() -> str:
    return secrets.token_urlsafe(KEY_BYTES)


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def _sign(key: str, payload: str) -> str:
    return _b64(hmac.new(key.encode(), f"{PREFIX}.{payload}".encode(), hashlib.sha256).digest())


def issue(key: str, grant: ViewGrant) -> str:
    """``rcv1.<payload>.<signature>``: URL- and path-safe (base64url, dots)."""
    payload = _b64(json.dumps({"r": grant.robot_id, "o": grant.operator,
                               "e": round(grant.expires_at, 3)},
                              separators=(",", ":")).encode())
    return f"{PREFIX}.{payload}.{_sign(key, payload)}"


def verify(key: str, robot_id: str, token: str, now: float) -> ViewGrant:
    """The grant ``token`` carries, if it is this robot's, unaltered and not expired."""
    prefix, _, rest = token.partition(".")
    payload, _, signature = rest.partition(".")
    if prefix != PREFIX or not payload or not signature:
        raise ViewTokenError("not a view token")
    if not hmac.compare_digest(signature, _sign(key, payload)):
        raise ViewTokenError("the token is not signed with this robot's key (another "
                             "robot's token, or an altered one)")
    try:
        fields = json.loads(_unb64(payload))
        grant = ViewGrant(str(fields["r"]), str(fields["o"]), float(fields["e"]))
    except (binascii.Error, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise ViewTokenError(f"the token's payload is unreadable: {e}") from None
    if grant.robot_id != robot_id:
        raise ViewTokenError(f"the token is for robot {grant.robot_id}, not {robot_id}")
    if now >= grant.expires_at:
        raise ViewTokenError(f"the token expired {now - grant.expires_at:.0f} s ago: open "
                             "the 3D view from the console again")
    return grant
