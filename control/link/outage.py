"""What the control process does when the server stops answering (pure logic).

Recording goes on whatever happens, and uploads wait in the outbox. Whether the robot may go
on moving depends on who can stop it: with a person at the leader arm (or the simulated
operator), the handle's buttons and the arm itself still take over, so an outage is only
reported. When the console's buttons are the operator's only way in, nobody could take over
or press e-stop any more, so a moving robot goes to SAFE and waits there for a reset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from control.core.modes import Mode

MOVING = frozenset({Mode.POLICY, Mode.TELEOP})


@dataclass
class CommsWatch:
    timeout_s: float  # without an answer for longer than this, the server counts as gone
    console_is_operator: bool
    _reported: bool = False

    def check(self, unreachable_s: float, mode: Mode) -> Literal["fault", "alert"] | None:
        if unreachable_s <= self.timeout_s:
            self._reported = False  # back: the next outage is reported again
            return None
        if self.console_is_operator and mode in MOVING:
            self._reported = True
            return "fault"
        if not self._reported:
            self._reported = True
            return "alert"
        return None
