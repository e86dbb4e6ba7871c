"""Joint-by-joint calibration: zero offsets and directions, written back into the config.

The motors are put in motor mode with zero gains and zero torque (limp, so a person can
move them) and read raw, without the configured direction and offset. For each joint the
person holds it at its zero pose (offset = the motor's reading there), then moves it in
the joint's positive direction (direction = the sign of the motor's motion). The motors'
own zero is never touched: set-zero would make the offsets meaningless on the next boot of
a firmware that forgets it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from control.core.devices import MotorCommand
from control.hardware.bus import BusFault, CalibrationError, MitMotorBus, MotorSpec
from control.hardware.config import BusConfig, ConfigError, load_config, write_calibration
from control.hardware.mit import describe

Calibration = dict[tuple[str, int], tuple[float, int]]


def calibrate(path: str | Path, *, ask: Callable[[str], str] = input,
              say: Callable[[str], None] = print, buses: Sequence[str] | None = None,
              min_motion: float = 0.1, attempts: int = 3, reply_timeout: float = 0.05
              ) -> Calibration:
    """Calibrate every motor of the named buses (all by default) and write the file."""
    config = load_config(path)
    names = [b.name for b in config.buses]
    unknown = sorted(set(buses or ()) - set(names))
    if unknown:
        raise ConfigError(f"bus: no bus named {', '.join(unknown)} (known: {', '.join(names)})")
    result: Calibration = {}
    for bus in config.buses:
        if buses is None or bus.name in buses:
            result.update(_calibrate_bus(bus, ask, say, min_motion, attempts, reply_timeout))
    write_calibration(path, result)
    say(f"wrote {len(result)} zero offsets and directions to {path}")
    return result


def _calibrate_bus(bus: BusConfig, ask: Callable[[str], str], say: Callable[[str], None],
                   min_motion: float, attempts: int, reply_timeout: float) -> Calibration:
    raw = [MotorSpec(m.id, m.model, m.joint) for m in bus.motors]
    result: Calibration = {}
    with MitMotorBus(bus.channel, bus.interface, raw, master_id=bus.master_id,
                     reply_timeout=reply_timeout, enable_timeout=reply_timeout,
                     calibrated=False) as motors:
        motors.enable()
        try:
            say(f"bus {bus.name}: {len(raw)} motors limp")
            # The firmware never reports its ranges: a wrong variant mis-scales silently, so
            # say which ones these readings assume.
            for m in bus.motors:
                say(f"  motor {m.id} ({m.joint}) read as {describe(m.model)}")
            for i, m in enumerate(bus.motors):
                ask(f"Move {m.joint} to its zero pose, then press Enter ")
                zero = _reading(motors, i)
                for _ in range(attempts):
                    ask(f"Move {m.joint} a little in its positive direction, then press Enter ")
                    moved = _reading(motors, i) - zero
                    if abs(moved) >= min_motion:
                        break
                    say(f"{m.joint} moved {moved:+.3f} rad; move it at least {min_motion} rad")
                else:
                    raise CalibrationError(f"{m.joint} did not move by {min_motion} rad in "
                                           f"{attempts} tries")
                direction = 1 if moved > 0 else -1
                result[(bus.name, m.id)] = (zero, direction)
                say(f"{m.joint}: zero_offset {zero:+.4f} rad, direction {direction:+d}")
        finally:
            motors.disable()
    return result


def _reading(motors: MitMotorBus, index: int) -> float:
    """A fresh raw position: one limp command cycle (the motor answers every frame). A
    reply is fresh when its stamp moved: on a bus gone silent every stamp stays where it
    was, and the last reading would be recorded as this pose's."""
    before = motors.motor_stamps[index]
    motors.write(MotorCommand.torques(np.zeros(len(motors.joint_names))))
    value = float(motors.exchange().position[index])
    if not np.isfinite(value) or motors.motor_stamps[index] <= before:
        raise BusFault(f"no reply from {motors.joint_names[index]} on {motors.channel}")
    return value
