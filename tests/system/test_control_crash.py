"""Fault injection on real processes: the control process killed mid-episode loses at most
the last second, and what it leaves is kept, marked partial, and valid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from contract.episode import Source, Status, load_episode, validate_episode
from contract.recorder import PARTIAL_PREFIX, recover_partials

pytestmark = pytest.mark.system


def test_kill_minus_nine_mid_episode_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    out = tmp_path / "episodes"
    proc = subprocess.Popen(
        [sys.executable, "-m", "robocopilot.cli", "control", "--task", "pick",
         "--policy", "scripted-degraded", "--episodes", "1", "--realtime", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    # Wait until recording has started, then let it run a few seconds of real time.
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any(out.glob(f"{PARTIAL_PREFIX}*")):
        time.sleep(0.1)
    assert any(out.glob(f"{PARTIAL_PREFIX}*")), "recording never started"
    time.sleep(3.5)
    partial = next(out.glob(f"{PARTIAL_PREFIX}*"))
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    # What was on disk at the kill: whole seconds of steps (one chunk file per second).
    chunks = sorted((partial / "chunks").glob("*.parquet"))
    [episode_dir] = recover_partials(out)
    assert validate_episode(episode_dir) == []
    episode = load_episode(episode_dir)
    assert episode.meta.status is Status.PARTIAL
    fps = episode.meta.fps
    # Every flushed second survives; only the second in progress (< fps steps) is lost.
    assert len(chunks) >= 1
    assert episode.meta.num_steps >= len(chunks) * fps
    assert np.all(np.diff(episode.steps["t"]) > 0)  # the steps, in order, none repeated
    assert set(episode.steps["source"]) <= {int(Source.POLICY), int(Source.HUMAN),
                                           int(Source.BLEND)}
    # Recovery is idempotent: a second pass finds nothing more to do.
    assert recover_partials(out) == []
