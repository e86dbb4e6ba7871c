"""How the robot goes from one action chunk to the next while inference takes time: the
three ways `benchmarks/async_inference.py` compares. Pure: chunks and instants in, the
action for each instant out, with a record of every switch and of the time the robot stood
waiting.

- ``sync``: the robot stops while the next chunk is computed, holding the last action; the
  new chunk starts when it lands (the world waited with the robot). No jump, but standing.
- ``async``: the current chunk goes on while the next is computed, and the new one takes
  over the moment it lands. Never standing (while the old chunk lasts), but the new chunk
  was computed from an older state and need not agree with what was executed meanwhile:
  the command jumps at the switch.
- ``rtc``: real-time chunking (Black et al., 2025). The next chunk is computed with the
  current one's actions for the inference time as a committed prefix it must agree with
  (`prefix`: the policy inpaints them), and the last of the overlap fading out; at the
  switch the old chunk hands over over a few actions (`blend_steps`). A chunk that comes
  later than the old one lasts holds the old one's last action, never nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

MODES = ("sync", "async", "rtc")


class ChunkSwitch(IntEnum):
    """What a recorded step's action did with the chunks (the `chunk_switch` column)."""

    NONE = 0  # went on with the chunk it ran before
    ON_TIME = 1  # the first action of a new chunk, landed while the old one lasted
    LATE = 2  # the first of a new chunk that landed after the old one had run out


@dataclass(frozen=True)
class ChunkStep:
    """One action given out: whether a new chunk took over at it, and whether the robot
    stood (held the last action, or position) instead of following a chunk."""

    switch: ChunkSwitch = ChunkSwitch.NONE
    standing: bool = False


@dataclass(frozen=True)
class ActionChunk:
    t0: float  # time of the newest observation it was computed from
    dt: float
    actions: np.ndarray
    # The policy's own doubt about this chunk (e.g. the spread of several samples, rad);
    # None when the policy does not say. And the arm it doubts most (ARM_SIDES), if it says.
    doubt: float | None = None
    doubt_arm: str | None = None

    def at(self, t: float) -> np.ndarray:
        """Linear interpolation between the chunk's actions (clamped at its start)."""
        x = max(0.0, (t - self.t0) / self.dt)
        k = int(np.floor(x))
        if k >= len(self.actions) - 1:
            return self.actions[-1].copy()
        frac = x - k
        return (1 - frac) * self.actions[k] + frac * self.actions[k + 1]

    @property
    def end(self) -> float:
        """Past this the chunk has nothing to say: its last action holds for one period."""
        return self.t0 + len(self.actions) * self.dt


@dataclass
class Switch:
    """One chunk taking over from another."""

    t: float
    # The largest jump of a joint command at the switch and over the blend after it: how far
    # a command lands from where the commands before it were heading (their last step
    # extrapolated), rad. A motion that goes on smoothly, speeding up or not, jumps ~0.
    jump: float
    late: bool  # the old chunk had run out: the robot held its last action meanwhile


@dataclass(frozen=True)
class Prefix:
    """What a new chunk must agree with (rtc): the current chunk's actions from the new
    chunk's first instant on, and how much each weighs (1: committed)."""

    actions: np.ndarray  # (k, action size)
    weights: np.ndarray  # (k,) in [0, 1]


@dataclass
class ChunkSchedule:
    mode: str = "async"
    blend_steps: int = 4  # rtc: actions over which a new chunk takes over
    joints: int | None = None  # leading action entries that are joint commands (jumps)
    chunk: ActionChunk | None = None
    switches: list[Switch] = field(default_factory=list)
    waited: float = 0.0  # s the robot stood holding (sync: inference; rtc: a late chunk)
    _previous: ActionChunk | None = None  # rtc: the chunk handing over
    _switched_at: float = -math.inf
    _waiting: bool = False  # sync: a chunk is on its way and the robot holds
    _hold: np.ndarray | None = None
    _last: tuple[float, np.ndarray] | None = None  # the last action served, and when
    _before_last: np.ndarray | None = None
    _switch_pending: bool = False
    _switch_late: bool = False
    _watching: int = 0  # actions after the last switch still counted into its jump

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"chunking mode must be one of {', '.join(MODES)}, got "
                             f"{self.mode!r}")
        if self.blend_steps < 0:
            raise ValueError(f"blend_steps cannot be negative, got {self.blend_steps}")

    def reset(self) -> None:
        self.chunk = self._previous = self._hold = self._last = self._before_last = None
        self._watching = 0
        self._waiting = self._switch_pending = False
        self._switched_at = -math.inf

    # -- asking for the next chunk ------------------------------------------------------------
    def requested(self, t: float) -> None:
        """A chunk was asked for at ``t`` (sync: the robot holds from now until it lands)."""
        if self.mode == "sync" and self.chunk is not None:
            self._waiting = True
            self._hold = self._last[1] if self._last is not None else self.chunk.at(t)

    def prefix(self, t: float, latency: float, horizon: int) -> Prefix | None:
        """rtc: for a chunk asked for at ``t`` that takes ``latency`` to come and holds
        ``horizon`` actions, the current chunk's actions at its instants: those that will
        have run when it lands (and the switch's blend) committed, the rest of the overlap
        fading to nothing. None where there is nothing to agree with."""
        chunk = self.chunk
        if self.mode != "rtc" or chunk is None:
            return None
        dt = chunk.dt
        # Up to its last action: past it the chunk only holds that action (`ActionChunk.end`),
        # a stop no new chunk should be made to agree with.
        last = chunk.t0 + (len(chunk.actions) - 1) * dt
        times = [t + k * dt for k in range(horizon) if t + k * dt <= last + 1e-9]
        if not times:
            return None
        actions = np.stack([chunk.at(s) for s in times])
        committed = min(len(times), math.ceil(latency / dt) + 1 + self.blend_steps)
        weights = np.zeros(len(times))
        weights[:committed] = 1.0
        rest = len(times) - committed
        if rest > 0:
            weights[committed:] = np.linspace(1.0, 0.0, rest + 2)[1:-1]
        return Prefix(actions, weights)

    # -- a chunk lands ------------------------------------------------------------------------
    def accept(self, chunk: ActionChunk, now: float) -> None:
        """``chunk`` has arrived at ``now`` (a valid one)."""
        old = self.chunk
        if self.mode == "sync" and self._waiting:
            # The robot held since the request: the chunk starts from here.
            chunk = ActionChunk(now, chunk.dt, chunk.actions, chunk.doubt, chunk.doubt_arm)
            self._waiting = False
        if self.mode == "rtc" and old is not None:
            self._previous, self._switched_at = old, now
        self.chunk = chunk
        self._switch_pending = old is not None
        self._switch_late = old is not None and now > old.end + 1e-9

    def drop(self) -> None:
        """The newest chunk was refused: nothing is executed (the loop holds position)."""
        self.chunk = self._previous = None
        self._waiting = False

    def ran_out(self, now: float) -> bool:
        """The chunk executing has no action left for ``now`` and the next is late (sync's
        standing for its chunk is by design, not late)."""
        return (self.chunk is not None and not self._waiting
                and now > self.chunk.end + 1e-9)

    # -- the loop's action ----------------------------------------------------------------------
    def action(self, now: float) -> tuple[np.ndarray | None, bool]:
        """The action for ``now``, and whether the robot is standing waiting for a chunk;
        None where there is nothing to execute (no chunk, or async's ran out: the loop then
        holds position, which counts as standing)."""
        chunk = self.chunk
        if chunk is None:
            return None, False
        standing = False
        if self._waiting:
            assert self._hold is not None
            out, standing = self._hold.copy(), True
        elif now > chunk.end + 1e-9:
            if self.mode == "async":  # nothing to give: the loop holds position
                if self._last is not None:
                    self.waited += max(0.0, now - self._last[0])
                    self._last = (now, self._last[1])
                return None, True
            out, standing = chunk.actions[-1].copy(), True  # late: hold, never nothing
        else:
            out = chunk.at(now)
            previous = self._previous
            if previous is not None:
                a = 1.0 if self.blend_steps == 0 else (
                    (now - self._switched_at) / (self.blend_steps * chunk.dt))
                if a >= 1.0:
                    self._previous = None
                else:
                    out = (1 - a) * previous.at(now) + a * out
        if self._last is not None:
            if standing:
                self.waited += max(0.0, now - self._last[0])
            last = self._last[1]
            heading = last if self._before_last is None else 2 * last - self._before_last
            n = self.joints or len(out)
            jump = float(np.abs(out[:n] - heading[:n]).max())
            if self._switch_pending:
                self.switches.append(Switch(now, jump, self._switch_late))
                self._watching = self.blend_steps
            elif self._watching > 0 and self.switches:
                self.switches[-1].jump = max(self.switches[-1].jump, jump)
                self._watching -= 1
            self._before_last = last
        self._switch_pending = False
        self._last = (now, out)
        return out, standing
