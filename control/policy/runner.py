"""Policies as the control process sees them, and the runner that keeps them off the loop.

A `Policy` maps an observation history to an action chunk. The `PolicyRunner` asks for a new
chunk every `replan_every` actions, on a worker thread (real time) or at simulated latency
(lockstep, deterministic), and serves the loop an action for any instant by interpolating
the newest valid chunk. Actions already in the past when a chunk arrives are skipped by
timestamp; a chunk that is late, non-finite or outside the joint limits is never executed:
the loop holds position and the operator is alerted.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from control.tasks.base import Observation


class Policy(Protocol):
    @property
    def obs_horizon(self) -> int: ...

    @property
    def action_dt(self) -> float:
        """Seconds between consecutive actions of a chunk."""
        ...

    def infer(self, history: Sequence[Observation]) -> np.ndarray:
        """Action chunk (horizon × action size); action k is for time t_obs + k·action_dt."""
        ...


@dataclass(frozen=True)
class ActionChunk:
    t0: float  # time of the newest observation it was computed from
    dt: float
    actions: np.ndarray
    # The policy's own doubt about this chunk (e.g. the spread of several samples, rad);
    # None when the policy does not say.
    doubt: float | None = None

    def at(self, t: float) -> np.ndarray:
        """Linear interpolation between the chunk's actions (clamped at its start)."""
        x = max(0.0, (t - self.t0) / self.dt)
        k = min(int(x), len(self.actions) - 1)
        if k + 1 >= len(self.actions):
            return self.actions[-1].copy()
        frac = x - k
        return (1 - frac) * self.actions[k] + frac * self.actions[k + 1]

    @property
    def end(self) -> float:
        """Past this the chunk has nothing to say: its last action holds for one period."""
        return self.t0 + len(self.actions) * self.dt


class ProposalStatus:
    OK = "ok"
    NONE = "none"  # no chunk yet
    LATE = "late"  # the newest chunk ran out before the next one arrived
    INVALID = "invalid"  # the newest chunk was refused (non-finite, out of limits, bad shape)


@dataclass(frozen=True)
class RunnerConfig:
    # Actions executed from a chunk before the next is asked for; None: the policy's own
    # `action_horizon` when it declares one (a diffusion policy's checkpoint does), else 1.
    replan_every: int | None = None
    lockstep: bool = True  # simulate inference latency in sim time instead of a thread
    simulated_latency: float = 0.03  # s, lockstep only: when a requested chunk lands
    limit_margin: float = 0.02  # rad tolerated beyond a joint limit before a chunk is refused


class PolicyRunner:
    def __init__(self, policy: Policy, action_size: int, joint_lower: np.ndarray,
                 joint_upper: np.ndarray, config: RunnerConfig | None = None) -> None:
        self.policy = policy
        self.config = config or RunnerConfig()
        self.action_size = action_size
        self._lower = joint_lower
        self._upper = joint_upper
        self._history: collections.deque[Observation] = collections.deque(
            maxlen=max(1, policy.obs_horizon))
        self._chunk: ActionChunk | None = None
        self._pending: tuple[float, ActionChunk | None, str] | None = None  # lockstep
        self._requested_at: float | None = None
        self._busy = False  # a chunk is being computed (or waits for its simulated latency)
        self._generation = 0  # bumped by reset(): results of older requests are dropped
        self.last_error = ""
        self.status = ProposalStatus.NONE
        self.chunks_received = 0
        self.chunks_refused = 0
        # Expected time from request to chunk: simulated, or measured on the worker thread.
        self._latency = self.config.simulated_latency
        self.replan_every = (self.config.replan_every
                             or int(getattr(policy, "action_horizon", 1) or 1))
        # Threaded mode
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._request: tuple[int, list[Observation]] | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self._stop.clear()
        if not self.config.lockstep and self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="policy", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def reset(self) -> None:
        """Forget history and chunks (new episode, or control handed back to the policy:
        the next chunk must come from the current state)."""
        with self._lock:
            self._history.clear()
            self._chunk = None
            self._pending = None
            self._request = None
            self._requested_at = None
            self._busy = False
            self._generation += 1
            self.status = ProposalStatus.NONE
            self.last_error = ""

    # -- loop side --------------------------------------------------------------------------
    def observe(self, obs: Observation) -> None:
        """Called at the policy rate with the newest observation; asks for a chunk when due."""
        with self._lock:
            self._history.append(obs)
            dt = self.policy.action_dt
            chunk = self._chunk
            due = (self._requested_at is None
                   or obs.time - self._requested_at >= self.replan_every * dt - 1e-9
                   # the chunk would run out before a new one can land: ask now
                   or (chunk is not None and chunk.end - obs.time <= self._latency + dt))
            if not due or self._busy:
                return
            self._requested_at = obs.time
            self._busy = True
            history = list(self._history)
            generation = self._generation
        if self.config.lockstep:
            chunk, error = self._infer(history)
            self._pending = (obs.time + self.config.simulated_latency, chunk, error)
        else:
            with self._lock:
                self._request = (generation, history)
            self._wake.set()

    def proposal(self, now: float) -> np.ndarray | None:
        """The policy's action for ``now``, or None (with `status` saying why)."""
        if self._pending is not None and now >= self._pending[0] - 1e-12:
            _, chunk, error = self._pending
            self._pending = None
            self._accept(chunk, error, self._generation)
        with self._lock:
            chunk = self._chunk
            if chunk is None:
                if self.status == ProposalStatus.OK:
                    self.status = ProposalStatus.NONE
                return None
            if now > chunk.end + 1e-9:
                self.status = ProposalStatus.LATE
                return None
            self.status = ProposalStatus.OK
            return chunk.at(now)

    def current_chunk(self) -> ActionChunk | None:
        """The chunk the loop is executing (for display: the proposal's future)."""
        with self._lock:
            return self._chunk

    # -- inference ----------------------------------------------------------------------------
    def _infer(self, history: list[Observation]) -> tuple[ActionChunk | None, str]:
        t0 = history[-1].time
        try:
            actions = np.asarray(self.policy.infer(history), dtype=float)
            # Read on the thread that ran infer, before anything else can ask again.
            doubt = getattr(self.policy, "last_doubt", None)
        except Exception as exc:  # a crashing policy must not take the loop with it
            return None, f"policy raised {type(exc).__name__}: {exc}"
        if actions.ndim != 2 or actions.shape[1] != self.action_size or len(actions) == 0:
            return None, f"chunk shape {actions.shape}, expected (H, {self.action_size})"
        if not np.all(np.isfinite(actions)):
            return None, "chunk holds NaN or inf"
        joints = actions[:, : len(self._lower)]
        m = self.config.limit_margin
        if np.any(joints < self._lower - m) or np.any(joints > self._upper + m):
            return None, "chunk leaves the joint limits"
        return ActionChunk(t0, self.policy.action_dt, actions,
                           None if doubt is None else float(doubt)), ""

    def _accept(self, chunk: ActionChunk | None, error: str, generation: int) -> None:
        with self._lock:
            if generation != self._generation:
                return  # asked before a reset: describes a state that is gone
            self._busy = False
            if chunk is None:
                self._chunk = None
                self.status = ProposalStatus.INVALID
                self.last_error = error
                self.chunks_refused += 1
            else:
                self._chunk = chunk
                self.chunks_received += 1

    def _worker(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                request, self._request = self._request, None
            if request is None:
                continue
            started = time.perf_counter()
            chunk, error = self._infer(request[1])
            self._latency = 0.8 * self._latency + 0.2 * (time.perf_counter() - started)
            self._accept(chunk, error, request[0])
