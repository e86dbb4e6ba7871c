"""Helpers shared by the learning tests (no tests here): recorded episodes, tiny configs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from control.session import ControlSession, SimRunConfig
from learning.config import PolicyConfig, TrainConfig

# One thread per test process: pytest-xdist already runs one process per core, and
# oversubscribed OpenMP threads make small networks many times slower.
torch.set_num_threads(1)

TINY_POLICY = PolicyConfig(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16,
                           lowdim_feature_dim=16)
TINY = TrainConfig(policy=TINY_POLICY, steps=20, batch_size=8, lr=3e-3, warmup_steps=2,
                   val_every=10, checkpoint_every=10, val_fraction=0.34)


def tiny(**overrides: object) -> TrainConfig:
    return replace(TINY, **overrides)  # type: ignore[arg-type]


def record_demos(root: Path, episodes: int, session_id: str = "test", seconds: float = 2.0,
                 cameras: tuple[int, int] | None = None, seed: int = 0) -> list[Path]:
    """Simulated-operator teleop demonstrations of `pick`, cut to ``seconds``."""
    config = SimRunConfig(task="pick", episodes=episodes, seed=seed, episode_seconds=seconds,
                          image_size=cameras)
    session = ControlSession(config)
    session.record_to(root, operator="simulated", session_id=session_id)
    summaries = session.run()
    session.close()
    return [Path(s.saved) for s in summaries if s.saved is not None]
