"""Named training settings: what an operator picks instead of writing job parameters.

The server enqueues a round's training from the session's preset and the console offers
these names; the worker reads the parameters (learning.worker.train_config). A preset
names one of the worker's configs (learning.config.CONFIGS) and its overrides.

A lab adds its own (or redefines these) in a TOML file the server reads at start
(``ROBOCOPILOT_TRAINING_PRESETS``), one table per preset::

    [overnight]
    description = "the small policy, 20 000 steps, for a night on the lab's CPU box"
    finetune_steps = 5000
    [overnight.params]
    config = "small"
    steps = 20000
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    params: dict[str, Any] = field(default_factory=dict)  # a training job's params
    finetune_steps: int | None = None  # a Continual DAgger fine-tune's; None: as training

    def job_params(self, *, name: str, finetune: bool) -> dict[str, Any]:
        """A job's params: the preset's, the job's name, and for a fine-tune its shorter
        step count."""
        params = {**self.params, "name": name}
        if finetune and self.finetune_steps is not None:
            params["steps"] = self.finetune_steps
        return params

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "params": self.params,
                "finetune_steps": self.finetune_steps}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Preset:
        return cls(d["name"], d["description"], dict(d.get("params") or {}),
                   d.get("finetune_steps"))


def round_job_name(session_name: str, index: int) -> str:
    """The name of the training job that follows a session's round (server.round_driver
    enqueues it; the autopilot finds it by that name after a restart)."""
    return f"{session_name}-round-{index}"


def batched_job_name(session_name: str) -> str:
    """The name of the final from-scratch training on all a session's episodes."""
    return f"{session_name}-batched"


PRESETS = {p.name: p for p in (
    Preset("quick", "a first look: 800 steps of the small policy (a few minutes on a CPU); "
           "enough to see the loop go round, not to teach a task",
           {"config": "small", "steps": 800}, finetune_steps=300),
    Preset("small", "the small policy, 3000 steps (tens of minutes on a CPU); what the "
           "simulated tasks are taught with",
           {"config": "small"}, finetune_steps=1000),
    Preset("paper", "the paper-size policy, 50 000 steps: for a GPU worker",
           {"config": "paper"}, finetune_steps=10_000),
)}  # the built-in presets
DEFAULT = "small"

_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
_KEYS = {"description", "params", "finetune_steps"}


class PresetError(ValueError):
    """A lab's presets file that cannot be used, said with the file and the preset."""


def parse_presets(text: str, source: str) -> dict[str, Preset]:
    """The presets of a TOML file's text (``source`` names it in errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PresetError(f"{source}: not TOML: {exc}") from exc
    presets = {}
    for name, table in data.items():
        where = f"{source}: preset {name!r}"
        if not _NAME.fullmatch(name):
            raise PresetError(f"{where}: a name is 1-64 of a-z, 0-9, '_' and '-', starting "
                              "with a letter or digit")
        if not isinstance(table, dict):
            raise PresetError(f"{where}: is a value, not a table ([{name}])")
        if unknown := sorted(set(table) - _KEYS):
            raise PresetError(f"{where}: unknown keys {unknown}; a preset has "
                              f"{sorted(_KEYS)}")
        description, params = table.get("description"), table.get("params", {})
        steps = table.get("finetune_steps")
        if not isinstance(description, str) or not description.strip():
            raise PresetError(f"{where}: needs a description (what it is for, how long)")
        if not isinstance(params, dict):
            raise PresetError(f"{where}: params is a table of job parameters "
                              f"([{name}.params])")
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int)
                                  or steps < 1):
            raise PresetError(f"{where}: finetune_steps must be a positive integer, "
                              f"not {steps!r}")
        presets[name] = Preset(name, description.strip(), params, steps)
    return presets


def load_presets(path: Path | None) -> dict[str, Preset]:
    """The built-in presets with the lab's file's added (a name in both: the file's)."""
    if path is None:
        return dict(PRESETS)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PresetError(f"training presets file {path}: {exc}") from exc
    return {**PRESETS, **parse_presets(text, str(path))}
