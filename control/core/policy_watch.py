"""What the control core tells the operator about the policy while it drives (pure).

Two messages, each once per spell rather than once per cycle: the policy fell back to
holding (its chunk late or invalid), and the copilot asks for help (the doubt about the
chunk it runs is above the calibrated threshold, `learning.doubt.calibrate`).
"""

from __future__ import annotations

import math

from control.policy.runner import ProposalStatus


class PolicyWatch:
    def __init__(self, help_threshold: float | None) -> None:
        self.help_threshold = help_threshold  # rad; None: never asks
        self.help_requested = False  # a help request stands (the doubt is above threshold)
        self.help_requests: list[float] = []  # when each request started
        self._fallback = ""  # the fallback status last reported

    def fallback(self, driving: bool, status: str, error: str) -> str | None:
        """The alert for a policy that stopped proposing while it drives, when new."""
        if driving and status in (ProposalStatus.LATE, ProposalStatus.INVALID):
            if self._fallback == status:
                return None
            self._fallback = status
            detail = error if status == ProposalStatus.INVALID else "no fresh action chunk"
            return f"holding position: policy {status}: {detail}"
        if status == ProposalStatus.OK:
            self._fallback = ""
        return None

    def help(self, now: float, driving: bool, doubt: float, arm: str | None = None
             ) -> str | None:
        """The help request when the doubt has just crossed the threshold: which arm the
        policy is unsure of (``arm``, when it says) and how unsure, against the threshold."""
        threshold = self.help_threshold
        asking = threshold is not None and driving and not math.isnan(doubt) and doubt > threshold
        started = asking and not self.help_requested
        self.help_requested = asking
        if not started:
            return None
        assert threshold is not None
        self.help_requests.append(now)
        which = f" of the {arm} arm" if arm else ""
        return (f"the policy is unsure{which} (doubt {doubt:.3f} rad, {doubt / threshold:.1f}× "
                f"the help threshold {threshold:.3f}): take over?")
