"""Intervention statistics, pure: from episode summaries to per-round and per-session
figures (the paper's "% intervention steps" and friends), with Wilson 95 % intervals."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from contract.intervals import wilson_interval


@dataclass(frozen=True)
class EpisodeSummary:
    """What statistics need of an episode (the server's row, or learning's own)."""

    round_id: str | None
    num_steps: int
    num_human_steps: int
    num_interventions: int
    success: bool | None  # None: not labelled
    subtasks: dict[str, bool | None] = field(default_factory=dict)
    discarded: bool = False


@dataclass(frozen=True)
class Rate:
    successes: int
    n: int
    low: float
    high: float

    @property
    def value(self) -> float | None:
        return self.successes / self.n if self.n else None

    @classmethod
    def of(cls, successes: int, n: int) -> Rate:
        low, high = wilson_interval(successes, n)
        return cls(successes, n, low, high)


@dataclass(frozen=True)
class Stats:
    episodes: int
    steps: int  # = dataset size in transitions
    human_steps: int
    interventions: int
    # Fraction of steps a human drove: the paper's "% intervention steps".
    human_step_fraction: float | None
    interventions_per_episode: float | None
    # Policy-driven steps per intervention; None while no intervention happened.
    mean_autonomous_steps_between_interventions: float | None
    # Episodes with any intervention. The interval is over episodes, not steps: steps of
    # one episode are far from independent, so a binomial interval over them is too narrow.
    intervened: Rate
    success: Rate  # over labelled episodes
    # Labelled successes that the policy reached without any intervention.
    autonomous_success: Rate
    subtasks: dict[str, Rate]


def summarize(episodes: Iterable[EpisodeSummary]) -> Stats:
    """Discarded episodes count for nothing (they are not in the dataset either)."""
    kept = [e for e in episodes if not e.discarded]
    steps = sum(e.num_steps for e in kept)
    human = sum(e.num_human_steps for e in kept)
    interventions = sum(e.num_interventions for e in kept)
    labelled = [e for e in kept if e.success is not None]
    wins = sum(1 for e in labelled if e.success)
    autonomous = sum(1 for e in labelled if e.success and e.num_interventions == 0)
    names: dict[str, None] = {}
    for e in kept:
        names.update(dict.fromkeys(e.subtasks))
    subtasks = {}
    for name in names:
        outcomes = [e.subtasks[name] for e in kept if e.subtasks.get(name) is not None]
        subtasks[name] = Rate.of(sum(1 for o in outcomes if o), len(outcomes))
    n = len(kept)
    return Stats(
        episodes=n, steps=steps, human_steps=human, interventions=interventions,
        human_step_fraction=human / steps if steps else None,
        interventions_per_episode=interventions / n if n else None,
        mean_autonomous_steps_between_interventions=(
            (steps - human) / interventions if interventions else None),
        intervened=Rate.of(sum(1 for e in kept if e.num_interventions > 0), n),
        success=Rate.of(wins, len(labelled)),
        autonomous_success=Rate.of(autonomous, len(labelled)),
        subtasks=subtasks,
    )


def by_round(episodes: Sequence[EpisodeSummary], round_ids: Sequence[str]
             ) -> dict[str, Stats]:
    """Stats per round, in the given order; rounds without episodes get empty stats."""
    groups: dict[str, list[EpisodeSummary]] = {r: [] for r in round_ids}
    for e in episodes:
        if e.round_id in groups:
            groups[e.round_id].append(e)
    return {r: summarize(groups[r]) for r in round_ids}
