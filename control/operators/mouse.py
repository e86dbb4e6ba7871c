"""A person teleoperating the simulated robot with the mouse, from the 3D view.

Each hand has a transform gizmo in the view. Dragging one takes over from the policy (the
take-over button, pressed for the person), and from then on the person's simulated hand
pushes the leader (`LeaderHand`, as the simulated operator's does) toward the arm joints
that inverse kinematics finds for the gizmo's pose, a bounded step at a time, so the
follower follows through the same bilateral law as on the real leader arm. The other hand
holds where it is. Letting go of the gizmo keeps the arm there; Release in the view hands
control back to the policy. The grippers follow the view's trigger sliders.
"""

from __future__ import annotations

import threading

import numpy as np
import pinocchio as pin

from control.core.modes import Mode
from control.operators.inputs import Button, InputBus
from control.operators.simulated import LeaderHand
from control.robot.description import ARM_SIDES, RobotDescription
from control.sim.backend import SimBackend
from control.tasks.base import Observation
from control.tasks.motion import ArmDriver


class MouseOperator:
    def __init__(self, robot: RobotDescription, bus: InputBus, sim: SimBackend) -> None:
        self.bus = bus
        self.hand = LeaderHand(sim)
        self.driver = ArmDriver(robot)
        self._arm = np.array([self.driver.layout.index(n) for n in self.hand.joint_names])
        self._targets: dict[str, pin.SE3] = {}  # set from the view's thread
        self._triggers = np.zeros(len(ARM_SIDES))
        self._lock = threading.Lock()
        self.grabs = 0  # take-overs by dragging a gizmo

    # -- from the view (its own thread) -------------------------------------------------------
    def drag(self, side: str, position: np.ndarray, wxyz: np.ndarray) -> None:
        """The gizmo of ``side`` is at this pose (world frame)."""
        if side not in ARM_SIDES:
            raise ValueError(f"no hand {side!r}")
        quat = pin.Quaternion(float(wxyz[0]), float(wxyz[1]), float(wxyz[2]), float(wxyz[3]))
        target = pin.SE3(quat.normalized().matrix(), np.asarray(position, float))
        with self._lock:
            first = not self._targets
            self._targets[side] = target
        if first:
            self.grabs += 1
            self.bus.press(Button.TAKE_OVER, "viser")

    def set_trigger(self, side: str, value: float) -> None:
        with self._lock:
            self._triggers[list(ARM_SIDES).index(side)] = float(np.clip(value, 0.0, 1.0))
        self.bus.set_axes(gripper=self._triggers.copy())

    def let_go(self, press: bool = True) -> None:
        """Hands off the leader; ``press``: also press Release (control back to the
        policy), which the view's own Release button already does."""
        with self._lock:
            self._targets.clear()
        self.hand.let_go()
        if press:
            self.bus.press(Button.RELEASE, "viser")

    @property
    def holding(self) -> bool:
        with self._lock:
            return bool(self._targets)

    # -- from the control process -------------------------------------------------------------
    def observe(self, obs: Observation, mode: Mode) -> None:
        """At the policy rate: move the hand a step toward the gizmos' poses."""
        with self._lock:
            targets = dict(self._targets)
        if not targets or mode is Mode.SAFE:
            return
        # The hand not being dragged holds its place.
        goals = {side: targets[side] if side in targets else self.driver.tcp(obs, side)
                 for side in ARM_SIDES}
        action = self.driver.act(obs, goals, grippers={})
        self.hand.hold(action[self._arm])

    def apply(self) -> None:
        """Every physics step."""
        self.hand.apply()
