"""Named training settings: what an operator picks instead of writing job parameters.

The server enqueues a round's training from the session's preset and the console offers
these names; the worker reads the parameters (learning.worker.train_config). A preset
names one of the worker's configs (learning.config.CONFIGS) and its overrides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    params: dict[str, Any] = field(default_factory=dict)  # a training job's params
    finetune_steps: int | None = None  # a Continual DAgger fine-tune's; None: as training


PRESETS = {p.name: p for p in (
    Preset("quick", "a first look: 800 steps of the small policy (a few minutes on a CPU); "
           "enough to see the loop go round, not to teach a task",
           {"config": "small", "steps": 800}, finetune_steps=300),
    Preset("small", "the small policy, 3000 steps (tens of minutes on a CPU); what the "
           "simulated tasks are taught with",
           {"config": "small"}, finetune_steps=1000),
    Preset("paper", "the paper-size policy, 50 000 steps: for a GPU worker",
           {"config": "paper"}, finetune_steps=10_000),
)}
DEFAULT = "small"


def job_params(preset: str, *, name: str, finetune: bool) -> dict[str, Any]:
    """A job's params from ``preset``: its own, the job's name, and for a fine-tune its
    shorter step count."""
    chosen = PRESETS[preset]
    params = {**chosen.params, "name": name}
    if finetune and chosen.finetune_steps is not None:
        params["steps"] = chosen.finetune_steps
    return params
