"""The rollout processes of a collection or an evaluation (learning.rollouts) end with the
process that started them, however it ends: killed outright, it runs no cleanup of its
own, and workers left running went on recording into a folder that the next run collects
again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from learning.dataset import find_episode_dirs

ROOT = Path(__file__).resolve().parents[1]
SEEDS = 16

# Collects SEEDS demonstrations in two processes, and names the workers once the first
# episode is in.
SCRIPT = f"""
import multiprocessing, sys
from pathlib import Path
from learning.rollouts import RolloutSpec, run_episodes

def heard(result):
    pids = [p.pid for p in multiprocessing.active_children() if p.name.startswith("rollouts")]
    print("workers", *pids, flush=True)

if __name__ == "__main__":
    spec = RolloutSpec("pick", None, "train", "simulated", Path(sys.argv[1]),
                       episode_seconds=1.0)
    run_episodes(spec, range({SEEDS}), 2, heard)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def test_workers_stop_when_their_parent_is_killed_and_record_nothing_after(
        tmp_path: Path) -> None:
    out = tmp_path / "episodes"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout is not None
    line = proc.stdout.readline()  # the first episode is in
    assert line.startswith("workers"), line
    workers = [int(p) for p in line.split()[1:]]
    assert len(workers) == 2
    recorded = len(find_episode_dirs([out]))
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 300  # a hang guard: it measures nothing
    while any(_alive(p) for p in workers):
        assert time.monotonic() < deadline, "the workers outlived their parent"
        time.sleep(0.1)
    # At most the episode each worker was just finishing; never the rest of the seeds.
    assert len(find_episode_dirs([out])) <= recorded + 2 < SEEDS
