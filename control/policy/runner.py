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
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from control.policy.chunking import ActionChunk, ChunkSchedule, ChunkStep, ChunkSwitch, Prefix
from control.tasks.base import Observation

__all__ = ["ActionChunk", "Policy", "PolicyRunner", "ProposalStatus", "RunnerConfig",
           "observation_of"]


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


def observation_of(policy: Policy) -> str:
    """What ``policy`` observes: "cameras" (the wrist cameras and the robot's own state,
    what the real robot has), or "state", which reads the simulator's object poses. A
    policy that does not say is taken to read the state (the tasks' experts do)."""
    return str(getattr(policy, "observation", "state"))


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
    # From one chunk to the next (control.policy.chunking): "async" switches when the new
    # one lands, "sync" stands still while it is computed, "rtc" inpaints the committed
    # actions and blends over `blend_steps` actions.
    mode: str = "async"
    blend_steps: int = 4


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
        # A chunk computed, and when it lands (lockstep: at its simulated latency; threaded:
        # at once), with the generation it was asked in.
        self._pending: tuple[float, ActionChunk | None, str, int] | None = None
        self._requested_at: float | None = None
        self._busy = False  # a chunk is being computed (or waits for its simulated latency)
        self._generation = 0  # bumped by reset(): results of older requests are dropped
        self.last_error = ""
        self.status = ProposalStatus.NONE
        self.chunks_received = 0
        self.chunks_refused = 0
        # What the proposals since the last `take_step` did with the chunks: the loop asks
        # at its joint rate, a step is recorded at the policy rate.
        self._step = ChunkStep()
        # Expected time from request to chunk: simulated, or measured on the worker thread.
        self._latency = self.config.simulated_latency
        self.replan_every = (self.config.replan_every
                             or int(getattr(policy, "action_horizon", 1) or 1))
        # rtc's blend hands over from the chunk a switch interrupts, so it has to end before
        # the next switch: one that outlasts the replanning interval never ends, and the
        # robot follows each chunk but one, late (a policy asked at every action, such as
        # the tasks' experts, failed kitchen's grasp 4 times in 6 that way).
        self.schedule = ChunkSchedule(self.config.mode,
                                      min(self.config.blend_steps, self.replan_every - 1),
                                      joints=len(joint_lower))
        # Threaded mode
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._request: tuple[int, list[Observation], Prefix | None] | None = None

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
            self.schedule.reset()
            self._pending = None
            self._request = None
            self._requested_at = None
            self._busy = False
            self._generation += 1
            self._step = ChunkStep()
            self.status = ProposalStatus.NONE
            self.last_error = ""

    # -- loop side --------------------------------------------------------------------------
    def observe(self, obs: Observation) -> None:
        """Called at the policy rate with the newest observation; asks for a chunk when due."""
        with self._lock:
            self._history.append(obs)
            dt = self.policy.action_dt
            chunk = self.schedule.chunk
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
            latency = (self.config.simulated_latency if self.config.lockstep
                       else self._latency)
            prefix = self.schedule.prefix(obs.time, latency, len(chunk.actions)
                                          if chunk is not None else 0)
            self.schedule.requested(obs.time)
        if self.config.lockstep:
            chunk, error = self._infer(history, prefix)
            self._pending = (obs.time + self.config.simulated_latency, chunk, error,
                             generation)
        else:
            with self._lock:
                self._request = (generation, history, prefix)
            self._wake.set()

    def proposal(self, now: float) -> np.ndarray | None:
        """The policy's action for ``now``, or None (with `status` saying why)."""
        with self._lock:
            pending = self._pending
            if pending is not None and now >= pending[0] - 1e-12:
                self._pending = None
                self._accept(pending[1], pending[2], pending[3], now)
            schedule = self.schedule
            if schedule.chunk is None:
                if self.status == ProposalStatus.OK:
                    self.status = ProposalStatus.NONE
                return None
            switches = len(schedule.switches)
            action, standing = schedule.action(now)
            if len(schedule.switches) > switches or (standing and not self._step.standing):
                # Only when something happened: this runs at the joint rate.
                switch = self._step.switch
                if len(schedule.switches) > switches:
                    switch = max(switch, ChunkSwitch.LATE if schedule.switches[-1].late
                                 else ChunkSwitch.ON_TIME)
                self._step = ChunkStep(switch, standing or self._step.standing)
            late = action is None or schedule.ran_out(now)
            self.status = ProposalStatus.LATE if late else ProposalStatus.OK
            return action

    def take_step(self) -> ChunkStep:
        """Whether a chunk took over, and whether the robot stood, since the last call."""
        with self._lock:
            step, self._step = self._step, ChunkStep()
            return step

    def current_chunk(self) -> ActionChunk | None:
        """The chunk the loop is executing (for display: the proposal's future)."""
        with self._lock:
            return self.schedule.chunk

    # -- inference ----------------------------------------------------------------------------
    def _infer(self, history: list[Observation], prefix: Prefix | None = None
               ) -> tuple[ActionChunk | None, str]:
        t0 = history[-1].time
        inpaint = getattr(self.policy, "infer_with_prefix", None)
        try:
            if prefix is not None and inpaint is not None:
                # Real-time chunking: the chunk agrees with what will have run by its landing.
                actions = np.asarray(inpaint(history, prefix.actions, prefix.weights),
                                     dtype=float)
            else:
                actions = np.asarray(self.policy.infer(history), dtype=float)
            # Read on the thread that ran infer, before anything else can ask again.
            doubt = getattr(self.policy, "last_doubt", None)
            arm = getattr(self.policy, "last_doubt_arm", None)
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
                           None if doubt is None else float(doubt), arm), ""

    def _accept(self, chunk: ActionChunk | None, error: str, generation: int, now: float
                ) -> None:
        """A computed chunk lands at ``now`` (under the lock)."""
        if generation != self._generation:
            return  # asked before a reset: describes a state that is gone
        self._busy = False
        if chunk is None:
            self.schedule.drop()
            self.status = ProposalStatus.INVALID
            self.last_error = error
            self.chunks_refused += 1
        else:
            self.schedule.accept(chunk, now)
            self.chunks_received += 1
            if self.config.mode == "sync":
                # Its actions run from now (the robot waited): the next is due after
                # `replan_every` of them, not counted from when this one was asked for.
                self._requested_at = now

    def _worker(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                request, self._request = self._request, None
            if request is None:
                continue
            generation, history, prefix = request
            started = time.perf_counter()
            chunk, error = self._infer(history, prefix)
            self._latency = 0.8 * self._latency + 0.2 * (time.perf_counter() - started)
            with self._lock:  # the loop takes it at its next action
                self._pending = (-math.inf, chunk, error, generation)
