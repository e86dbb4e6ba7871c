"""Safety checks (pure): joint limits, device watchdogs, grab detection, safe start.

Each check looks at one cycle's readings and returns faults; the controller turns any fault
into SAFE (damping, never limp) and an operator alert.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from control.core.devices import JointState
from control.robot.description import JointLimit


@dataclass(frozen=True)
class Fault:
    # "position_limit" | "velocity_limit" | "torque_limit" | "watchdog" | "device" | "comms"
    kind: str
    device: str
    detail: str

    def __str__(self) -> str:
        return f"{self.device}: {self.kind}: {self.detail}"


@dataclass(frozen=True)
class JointLimits:
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray


@dataclass(frozen=True)
class SafetyConfig:
    position_margin: float = 0.05  # rad past a limit before it is a fault (sensor noise, bounce)
    velocity_factor: float = 1.5  # fault above this multiple of the rated joint speed
    # Fingers legitimately snap shut when a held object slips out under full grip force.
    gripper_velocity_factor: float = 10.0
    torque_factor: float = 1.05  # measured torque above the rating: a stuck or runaway motor
    watchdog_periods: float = 1.0  # a device silent for longer than this many periods faults
    # The base reports at 50 Hz (its own driver faults after its feedback timeout): a
    # reading that has not moved on for this long is a silent base.
    base_watchdog: float = 0.1  # s
    safe_kd_arm: float = 4.0  # N·m·s/rad damping in SAFE: the arm sinks slowly, never drops
    safe_kd_gripper: float = 20.0  # N·s/m
    max_alignment_error: float = 0.6  # rad: refuse to enable teleop farther apart than this
    align_speed: float = 0.5  # rad/s: the leader ramps into alignment no faster than this


def check_limits(device: str, state: JointState, limits: JointLimits,
                 config: SafetyConfig) -> list[Fault]:
    m = config.position_margin
    low = state.position < limits.lower - m
    high = state.position > limits.upper + m
    fast = np.abs(state.velocity) > config.velocity_factor * limits.velocity
    strong = np.abs(state.torque) > config.torque_factor * limits.torque
    # The common case at 500 Hz, in a few array operations: nothing past a limit, and every
    # reading finite (a NaN or inf makes the sum non-finite; an overflow to inf only sends
    # it down the full check below, which finds nothing non-finite then).
    if not (low | high | fast | strong).any() and math.isfinite(
            float(state.position.sum() + state.velocity.sum() + state.torque.sum())):
        return []
    faults = []
    for i in np.flatnonzero(low | high):
        faults.append(Fault("position_limit", device,
                            f"{limits.names[i]} at {state.position[i]:.3f} outside "
                            f"[{limits.lower[i]:.3f}, {limits.upper[i]:.3f}]"))
    for i in np.flatnonzero(fast):
        faults.append(Fault("velocity_limit", device,
                            f"{limits.names[i]} at {state.velocity[i]:.2f} (rated "
                            f"{limits.velocity[i]:.2f})"))
    for i in np.flatnonzero(strong):
        faults.append(Fault("torque_limit", device,
                            f"{limits.names[i]} at {state.torque[i]:.2f} (rated "
                            f"{limits.torque[i]:.2f})"))
    if not all(np.all(np.isfinite(v)) for v in (state.position, state.velocity, state.torque)):
        faults.append(Fault("device", device, "non-finite joint reading"))
    return faults


class Watchdog:
    """A device whose readings stop advancing (missed replies) faults within one period."""

    def __init__(self, device: str, period: float, config: SafetyConfig,
                 timeout: float | None = None) -> None:
        """``timeout``: seconds instead of ``config.watchdog_periods`` periods."""
        self.device = device
        self.timeout = (period * config.watchdog_periods if timeout is None else timeout) + 1e-9
        self._last_stamp: float | None = None
        self._last_fresh: float | None = None

    def check(self, stamp: float, now: float) -> Fault | None:
        if self._last_stamp is None or stamp > self._last_stamp:
            self._last_stamp = stamp
            self._last_fresh = now
            return None
        assert self._last_fresh is not None
        if now - self._last_fresh > self.timeout:
            return Fault("watchdog", self.device,
                         f"no fresh reading for {1e3 * (now - self._last_fresh):.1f} ms")
        return None


@dataclass(frozen=True)
class GrabConfig:
    threshold: float = 1.0  # N·m of external torque on any leader arm joint
    hold_time: float = 0.006  # s above threshold before it counts (a few ms: not a bump)
    # Readings in a row above the threshold, whatever the rate. On the emulated robot at
    # 100 Hz, late cycles put 1-3 readings in a row above 1 N·m, which hold_time alone (two
    # readings there) took for a hand; a hand stays for hundreds of ms. 5 readings: 50 ms
    # at 100 Hz, 8 ms at 500 Hz.
    min_readings: int = 5
    observer_gain: float = 60.0  # 1/s: bandwidth of the external-torque estimate


class MomentumObserver:
    """External joint torque from the motors as torque sensors (generalized-momentum
    observer, De Luca et al.): r = K·(p − p0 − ∫(τ + Cᵀq̇ − g − D·q̇ + r) dt), p = M q̇.
    Unlike differentiating velocity, it needs no acceleration and rejects the arm's own
    motion exactly, so a leader that tracks a fast follower reads zero, and a hand on it
    reads the hand's torque (first-order filtered at the gain). ``damping`` (D) is the
    joints' known viscous friction: left out, a leader moving at 8 rad/s reads its 0.4 N·m
    as a hand's, 40 % of the grab threshold."""

    def __init__(self, n: int, gain: float, damping: np.ndarray | None = None) -> None:
        self.gain = gain
        self.damping = np.zeros(n) if damping is None else np.asarray(damping, float)
        self.r = np.zeros(n)
        self._integral = np.zeros(n)
        self._impulse = np.zeros(n)  # external impulse so far: p − p0 − ∫(τ + Cᵀq̇ − g − D·q̇)
        self._known = np.zeros(n)  # τ + Cᵀq̇ − g − D·q̇ at the last sample
        self._p0: np.ndarray | None = None
        self._last_t: float | None = None

    def reset(self) -> None:
        self.r[:] = 0.0
        self._integral[:] = 0.0
        self._impulse[:] = 0.0
        self._p0 = None
        self._last_t = None

    def update(self, t: float, mass: np.ndarray, coriolis: np.ndarray, gravity: np.ndarray,
               velocity: np.ndarray, torque: np.ndarray) -> np.ndarray:
        p = mass @ velocity
        if self._last_t is not None and t == self._last_t:
            return self.r  # no time has passed (a clock that advances in physics steps)
        if self._p0 is None or self._last_t is None or t < self._last_t:
            self._p0, self._last_t = p, t
            self._known = self._known_torque(coriolis, gravity, velocity, torque)
            self._integral[:] = 0.0
            self._impulse[:] = 0.0
            self.r[:] = 0.0
            return self.r
        dt = t - self._last_t
        self._last_t = t
        # ṙ = K·(τ_ext − r), integrated exactly over the step: the same as the textbook
        # r = K·(p − p0 − ∫(τ + Cᵀq̇ − g − D·q̇ + r)) at the 500 Hz loop, and still stable when a
        # cycle comes late or the loop runs slower (K·dt ≥ 2 makes the Euler form diverge).
        known = self._known_torque(coriolis, gravity, velocity, torque)
        # Trapezoidal: the motor torque changes within a slow cycle (the PD law reacting to
        # the push), and holding the first sample over it would book that as the hand's.
        self._integral += 0.5 * (known + self._known) * dt
        self._known = known
        impulse = p - self._p0 - self._integral
        decay = math.exp(-self.gain * dt)
        self.r = decay * self.r + (1.0 - decay) * (impulse - self._impulse) / dt
        self._impulse = impulse
        return self.r

    def _known_torque(self, coriolis: np.ndarray, gravity: np.ndarray, velocity: np.ndarray,
                      torque: np.ndarray) -> np.ndarray:
        return torque + coriolis.T @ velocity - gravity - self.damping * velocity


class GrabDetector:
    """The operator grabbing the leader in POLICY mode: the observer's external torque
    above a threshold for a few milliseconds and over several readings in a row."""

    def __init__(self, config: GrabConfig | None = None) -> None:
        self.config = config or GrabConfig()
        self._since: float | None = None
        self._readings = 0

    def reset(self) -> None:
        self._since = None
        self._readings = 0

    def update(self, residual: np.ndarray, now: float) -> bool:
        # A non-finite residual is a sensor fault (check_limits reports it), not a hand.
        if not np.all(np.isfinite(residual)) or np.max(np.abs(residual)) < self.config.threshold:
            self.reset()
            return False
        if self._since is None:
            self._since = now
        self._readings += 1
        return (now - self._since >= self.config.hold_time - 1e-9
                and self._readings >= self.config.min_readings)


def alignment_error(leader: np.ndarray, follower: np.ndarray) -> float:
    return float(np.max(np.abs(leader - follower))) if len(leader) else 0.0


def ramp_toward(current: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """One bounded step of a joint-space ramp (safe start: bring the leader to the follower)."""
    return current + np.clip(goal - current, -max_step, max_step)


def limits_for(names: Sequence[str], table: Mapping[str, JointLimit]) -> JointLimits:
    """JointLimits in ``names`` order from `RobotDescription.joint_limits()`."""
    rows = [table[n] for n in names]
    return JointLimits(tuple(names), np.array([r.lower for r in rows]),
                       np.array([r.upper for r in rows]), np.array([r.velocity for r in rows]),
                       np.array([r.effort for r in rows]))
