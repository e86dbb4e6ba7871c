"""The control process's clocks, in one place: the joint loop's period and the policy's.

The session owns one `Timing` (in its `ControllerConfig`): the fixed-rate loop runs at the
joint period, the controller hands observations to the policy and records a step every
policy period, and the task environment acts at the policy period. The simulation's
physics timestep is the world's own (`WorldConfig.timestep`); a joint or policy period
that is not a whole number of physics steps is refused (`physics_steps`), since the
simulation would otherwise drift from the loop's clock.
"""

from __future__ import annotations

from dataclasses import dataclass

JOINT_PERIOD = 0.002  # s: the 500 Hz joint loop (the bus limit, DESIGN §6)
POLICY_PERIOD = 0.05  # s: 20 Hz, inside the 10–30 Hz policy band


@dataclass(frozen=True)
class Timing:
    joint_period: float = JOINT_PERIOD  # s per joint-loop cycle
    policy_period: float = POLICY_PERIOD  # s between observations to the policy (and steps)

    def __post_init__(self) -> None:
        if not (self.joint_period > 0 and self.policy_period > 0):
            raise ValueError(f"periods must be positive: joint {self.joint_period} s, "
                             f"policy {self.policy_period} s")
        if self.policy_period < self.joint_period:
            raise ValueError(f"the policy period {self.policy_period * 1e3:g} ms is shorter "
                             f"than one joint cycle ({self.joint_period * 1e3:g} ms)")

    @classmethod
    def at(cls, joint_hz: float, policy_hz: float = 1.0 / POLICY_PERIOD) -> Timing:
        if not (joint_hz > 0 and policy_hz > 0):
            raise ValueError(f"rates must be positive: joint {joint_hz} Hz, policy {policy_hz} Hz")
        return cls(1.0 / joint_hz, 1.0 / policy_hz)

    @property
    def joint_hz(self) -> float:
        return 1.0 / self.joint_period

    @property
    def fps(self) -> int:
        """Recorded steps per second."""
        return round(1.0 / self.policy_period)


def physics_steps(period: float, timestep: float) -> int:
    """Physics steps of ``timestep`` in one ``period``; a period that is not a whole number
    of steps is refused (simulated time would drift from the loop's clock)."""
    if not period > 0 or not timestep > 0:
        raise ValueError(f"period {period} s and physics timestep {timestep} s must be positive")
    n = round(period / timestep)
    if n < 1 or abs(n * timestep - period) > 1e-9 * max(1.0, period):
        raise ValueError(f"a {period * 1e3:g} ms period is not a whole number of the "
                         f"simulation's {timestep * 1e3:g} ms physics steps: choose a rate "
                         f"whose period is a multiple of it (e.g. {1 / timestep:g} Hz, "
                         f"{1 / (2 * timestep):g} Hz)")
    return n
