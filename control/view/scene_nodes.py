"""The task's scene drawn in the 3D view (control.view.scene reads it from the model): each
geom a mesh, the moving ones posed at every update, and the camera a browser opens with,
aimed once at the workspace and the robot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from control.view.scene import SceneGeom, mesh, workspace

Pose = tuple[np.ndarray, tuple[float, float, float, float]]  # position, wxyz


class SceneNodes:
    def __init__(self, server: Any) -> None:
        """``server``: the view's viser.ViserServer."""
        self.server = server
        self._moving: list[tuple[SceneGeom, Any]] = []  # the scene's geoms that move
        self._static: list[SceneGeom] = []
        self._aimed = False
        self._posed: dict[str, Pose] = {}  # as last sent

    @property
    def moving_geoms(self) -> list[SceneGeom]:
        return [geom for geom, _ in self._moving]

    def add(self, geoms: list[SceneGeom]) -> None:
        for geom in geoms:
            vertices, faces = mesh(geom)
            r, g, b, a = geom.rgba
            handle = self.server.scene.add_mesh_simple(
                f"/scene/{geom.name}", vertices, faces,
                color=(int(255 * r), int(255 * g), int(255 * b)),
                opacity=None if a >= 1 else a, flat_shading=geom.shape == "box",
                position=geom.position, wxyz=geom.wxyz)
            if geom.moves:
                self._moving.append((geom, handle))
        self._static = [g for g in geoms if not g.moves]
        self._aimed = False  # at the first update, with the robot where it stands

    def pose(self, scene: Sequence[Pose] | None, robot_at: tuple[float, float, float]) -> None:
        """The moving geoms where ``scene`` has them (``moving_geoms``' order); the first
        time, the camera on them and the robot (its torso at ``robot_at``)."""
        for (geom, handle), (position, wxyz) in zip(self._moving, scene or (), strict=False):
            last = self._posed.get(geom.name)
            # Only what moved goes over the websocket (objects rest most of an episode).
            if last is None or np.abs(last[0] - position).max() > 5e-4 or np.abs(
                    np.subtract(last[1], wxyz)).max() > 1e-3:
                handle.position, handle.wxyz = position, wxyz
                self._posed[geom.name] = (position, wxyz)
        if not self._aimed and (self._static or scene):
            # The furniture, or with none the objects, where a reset put them (only once an
            # episode runs), and the robot: parked objects (pick's spare bar) left aside.
            things = self._static or [replace(g, position=tuple(p)) for (g, _), (p, _) in
                                      zip(self._moving, scene or (), strict=False)]
            self._aimed = self._aim(things, robot_at)

    def show_moving(self, shown: bool) -> None:
        for _geom, handle in self._moving:
            handle.visible = shown

    def _aim(self, geoms: Sequence[SceneGeom], robot_at: Sequence[float]) -> bool:
        """The camera a browser opens with, on ``geoms`` and the robot: from the front left
        and above, far enough to hold them all. False when there is nothing to aim at."""
        seen = workspace(geoms, robot_at)
        if seen is None:
            return False
        centre, radius = seen
        distance = max(2.2, 2.6 * radius)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.position = tuple(
            centre + distance * np.array([0.75, 0.45, 0.5]))
        return True
