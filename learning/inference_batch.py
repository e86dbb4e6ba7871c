"""One policy shared by episodes stepped side by side: a forward pass for all of them
instead of one per episode.

Each episode's control session runs in a greenlet of its own, all on one thread, and sees
a `BatchedPolicy` (the `control.policy.runner.Policy` it would otherwise get from the checkpoint).
Its ``infer`` hands the observation history to the `InferenceBatcher` and switches away.
Once every episode still running waits for a chunk, one batched pass answers them all. An
episode that is not due for a chunk keeps stepping until it is, or until it ends, so the
batch always fills: no timeout decides when it runs, and which requests share a pass
depends only on the episodes themselves.

Greenlets rather than threads: the simulation steps in Python and MuJoCo hands the GIL
back on every step, so threads stepping side by side took turns at a thread switch per
physics step (4 episodes on threads took longer than one after the other, measured).
Switching greenlets happens only where an episode asks for a chunk.

Each episode samples with its own generator, reseeded with its seed, so its chunks are
what it would have drawn alone; only the floating-point order of the batched pass differs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import greenlet
import numpy as np
import torch

from control.tasks.base import Observation

Answer = tuple[np.ndarray, float | None]  # a chunk and its doubt


class BatchInference(Protocol):
    """What the batcher needs of a policy (`learning.policy_adapter.DiffusionPolicy`)."""

    @property
    def obs_horizon(self) -> int: ...

    @property
    def action_horizon(self) -> int: ...

    @property
    def action_dt(self) -> float: ...

    @property
    def device(self) -> str: ...

    def infer_many(self, requests: Sequence[tuple[Sequence[Observation], torch.Generator]]
                   ) -> list[Answer]: ...


class InferenceBatcher:
    def __init__(self, policy: BatchInference) -> None:
        self.policy = policy
        self._hub: greenlet.greenlet | None = None  # the greenlet `run` was called from
        self.passes = 0  # forward passes run
        self.requests = 0  # chunks answered

    def client(self) -> BatchedPolicy:
        return BatchedPolicy(self)

    def run(self, jobs: Sequence[Callable[[], None]]) -> None:
        """Each job (an episode, or a series of them, using this batcher's clients) on a
        greenlet of its own, side by side, until all have returned. A job that raises is
        dropped from the batch; the first such error is raised once the others are done."""
        if self._hub is not None:
            raise RuntimeError("the batcher is already running jobs")
        self._hub = greenlet.getcurrent()
        errors: list[BaseException] = []

        def guarded(job: Callable[[], None]) -> Callable[[], None]:
            def body() -> None:
                try:
                    job()
                except BaseException as exc:
                    errors.append(exc)
            return body

        # A running job switches back here with its request, or ends (switch returns None).
        running = [greenlet.greenlet(guarded(job)) for job in jobs]
        try:
            requests = [(g, g.switch()) for g in running]
            while True:
                waiting = [(g, r) for g, r in requests if not g.dead]
                if not waiting:
                    break
                answers = self._answer([r for _, r in waiting])
                requests = [(g, g.switch(a)) for (g, _), a in zip(waiting, answers, strict=True)]
        finally:
            self._hub = None
            for g in running:
                if not g.dead:
                    g.throw(greenlet.GreenletExit)
        if errors:
            raise errors[0]

    def infer(self, client: BatchedPolicy, history: Sequence[Observation]) -> Answer:
        hub = self._hub
        if hub is None or greenlet.getcurrent() is hub:
            # Not inside `run`: nobody to batch with.
            answer = self._answer([(client.generator, list(history))])[0]
        else:
            answer = hub.switch((client.generator, list(history)))
        if isinstance(answer, Exception):
            raise answer
        return answer

    def _answer(self, requests: list[tuple[torch.Generator, list[Observation]]]
                ) -> list[Answer | Exception]:
        pairs = [(history, gen) for gen, history in requests]
        self.passes += 1
        self.requests += len(pairs)
        try:
            return list(self.policy.infer_many(pairs))
        except Exception as batch_error:
            if len(pairs) == 1:
                return [batch_error]
        # A request the network cannot take (an observation without a key it was trained
        # on) must not fail the others: each is answered on its own.
        answers: list[Answer | Exception] = []
        for pair in pairs:
            try:
                answers.append(self.policy.infer_many([pair])[0])
            except Exception as exc:
                answers.append(exc)
        return answers


class BatchedPolicy:
    """One episode's view of the shared policy (a `control.policy.runner.Policy`)."""

    def __init__(self, batcher: InferenceBatcher) -> None:
        self._batcher = batcher
        self.generator = torch.Generator(device=batcher.policy.device)
        self.last_doubt: float | None = None

    @property
    def obs_horizon(self) -> int:
        return self._batcher.policy.obs_horizon

    @property
    def action_horizon(self) -> int:
        return self._batcher.policy.action_horizon

    @property
    def action_dt(self) -> float:
        return self._batcher.policy.action_dt

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def infer(self, history: Sequence[Observation]) -> np.ndarray:
        chunk, self.last_doubt = self._batcher.infer(self, history)
        return chunk
