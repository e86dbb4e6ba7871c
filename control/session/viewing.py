"""What a session shows at each policy step: the 3D view (robot, leader, proposal, the
task's scene as the simulation has it) and the wrist cameras live to the console."""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np

from control.core.controller import ControlCore
from control.link.frames import PREVIEW_SIZE, FrameFeed
from control.session.plant import Plant
from control.sim.backend import RendererUnavailableError
from control.tasks.base import Observation
from control.view.scene import geom_poses, task_geoms
from control.view.viser import RobotView


def add_scene(view: RobotView, plant: Plant) -> None:
    """The task's scene as the simulation has it (on hardware: the robot alone)."""
    if plant.sim is not None:
        view.add_scene(task_geoms(plant.sim.model, view.robot_links))


def show(view: RobotView | None, feed: FrameFeed | None, plant: Plant, core: ControlCore,
         obs: Observation, chunk: Sequence[np.ndarray] | None) -> FrameFeed | None:
    """Draw the step; returns the feed to keep offering to (None once no frame can be had:
    no offscreen GL on this machine)."""
    images: dict[str, np.ndarray] | None = None
    if view is not None:
        assert core.last_leader is not None
        alerts = " · ".join(f"{a.kind}: {a.message}" for a in core.alerts[-3:])
        images = plant.frames() or None  # the wrist cameras, as they are recorded
        scene = (geom_poses(plant.sim.data, view.moving_geoms)
                 if plant.sim is not None and view.moving_geoms else None)
        view.update(obs.joint_position, obs.base_pose, core.last_leader.position,
                    list(chunk) if chunk is not None else None,
                    f"**{core.mode.name}** · {core.modes.source.name.lower()} drives"
                    + (f"  \n{alerts}" if alerts else ""), images, scene)
    if feed is not None and feed.wants():
        try:
            feed.offer(images if images is not None else plant.preview(PREVIEW_SIZE))
        except RendererUnavailableError as exc:
            print(f"no live camera frames for the console: {exc}", file=sys.stderr)
            return None
    return feed
