"""The stopping rule, pure: from per-round statistics (oldest first) to a recommendation
with its reason. Each criterion is optional; the first one met recommends stopping."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from server.json_types import Integer, Number, PositiveInteger
from server.statistics import Stats


class StoppingRule(BaseModel):
    """Per-session settings (stored as JSON on the teaching session)."""

    model_config = ConfigDict(extra="forbid")
    # Numbers as JSON Schema means them (server.json_types): true or "1" is not one.

    # Stop when the upper 95 % bound of the intervened-episode fraction stays below this ...
    max_intervention_upper: Number | None = Field(default=0.2, ge=0, le=1)
    # ... for this many consecutive rounds.
    intervention_rounds: Integer = Field(default=2, ge=1)
    # Stop when the lower 95 % bound of labelled success in the last round exceeds this.
    min_success_lower: Number | None = Field(default=None, ge=0, le=1)
    # Stop when the human-step fraction has not fallen by min_improvement in this many
    # rounds since its best value: more teaching no longer pays.
    no_improvement_rounds: PositiveInteger | None = 3
    min_improvement: Number = Field(default=0.01, ge=0, le=1)
    # Rounds with fewer episodes say too little to act on and are ignored.
    min_episodes_per_round: Integer = Field(default=5, ge=1)


@dataclass(frozen=True)
class Recommendation:
    stop: bool
    reason: str
    criterion: str | None  # which criterion fired, None when continuing


def recommend(rule: StoppingRule, rounds: Sequence[Stats]) -> Recommendation:
    usable = [r for r in rounds if r.episodes >= rule.min_episodes_per_round]
    if not usable:
        return Recommendation(False, f"no round has {rule.min_episodes_per_round} or more "
                                     "episodes yet", None)
    if rule.max_intervention_upper is not None and len(usable) >= rule.intervention_rounds:
        recent = usable[-rule.intervention_rounds:]
        highs = [r.intervened.high for r in recent]
        if all(h < rule.max_intervention_upper for h in highs):
            return Recommendation(
                True, f"intervened-episode rate upper bound {max(highs):.3f} < "
                      f"{rule.max_intervention_upper} for the last "
                      f"{rule.intervention_rounds} rounds", "intervention")
    last = usable[-1]
    if (rule.min_success_lower is not None and last.success.n
            and last.success.low > rule.min_success_lower):
        return Recommendation(True, f"success lower bound {last.success.low:.3f} > "
                                    f"{rule.min_success_lower} in the last round", "success")
    fractions = [r.human_step_fraction for r in usable if r.human_step_fraction is not None]
    k = rule.no_improvement_rounds
    if k is not None and len(fractions) > k:
        best_before = min(fractions[:-k])
        best_recent = min(fractions[-k:])
        if best_recent > best_before - rule.min_improvement:
            return Recommendation(
                True, f"human-step fraction {best_recent:.3f} has not improved on "
                      f"{best_before:.3f} by {rule.min_improvement} in {k} rounds",
                "no_improvement")
    return Recommendation(False, f"{len(usable)} usable rounds; last human-step fraction "
                                 f"{_fmt(last.human_step_fraction)}, intervened-episode upper "
                                 f"bound {last.intervened.high:.3f}", None)


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"
