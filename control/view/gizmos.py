"""The 3D view's hand gizmos: in simulation, with a person at the console, a transform
gizmo per hand and a trigger slider per gripper drive the mouse operator
(`control.operators.mouse`); the gizmos sit on the hands until dragged, and Release lets go
of them. Acting needs the view's login, as every button does."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from control.operators.inputs import Button
from control.robot.description import ARM_SIDES

if TYPE_CHECKING:
    from control.operators.mouse import MouseOperator
    from control.view.viser import RobotView


class HandGizmos:
    def __init__(self, view: RobotView, operator: MouseOperator) -> None:
        self.view, self.operator = view, operator
        self.handles: dict[str, Any] = {}
        for side in ARM_SIDES:
            handle = view.server.scene.add_transform_controls(
                f"/hands/{side}", scale=0.15, disable_sliders=True)
            handle.on_update(self._drag_cb(side, handle))
            self.handles[side] = handle
            slider = view.server.gui.add_slider(f"{side} gripper (closed →)", 0.0, 1.0, 0.05,
                                                0.0)
            slider.on_update(self._trigger_cb(side, slider))

        def let_go(event: object) -> None:
            if view._allowed(event):
                operator.let_go(press=False)

        view.buttons[Button.RELEASE].on_click(let_go)

    def follow(self, q: np.ndarray) -> None:
        """On the hands of the robot at ``q`` (joints and base pose), until grabbed."""
        if self.operator.holding:
            return
        view = self.view
        for side, handle in self.handles.items():
            pose = view._kin.frame_pose(q, view.robot.tcp_frame(side))
            handle.position = pose.translation
            handle.wxyz = pin.Quaternion(pose.rotation).coeffs()[[3, 0, 1, 2]]

    def _drag_cb(self, side: str, handle: Any) -> Callable[[object], None]:
        def cb(event: object) -> None:
            if self.view._allowed(event):
                self.operator.drag(side, np.asarray(handle.position), np.asarray(handle.wxyz))

        return cb

    def _trigger_cb(self, side: str, slider: Any) -> Callable[[object], None]:
        def cb(event: object) -> None:
            if self.view._allowed(event):
                self.operator.set_trigger(side, float(slider.value))

        return cb
