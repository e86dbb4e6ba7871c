"""The task's scene for the 3D view, read from the simulation's MuJoCo model: the floor,
the furniture and the objects, each geom as a mesh in its body's place. Pure: the model in,
shapes and poses out (control.view.viser draws them).

A geom belongs to the scene when its body is not one of the robot's links (the view draws
the robot from its URDF). Furniture welded to the world is placed once; a geom whose body
moves (a free object, a door on its hinge) is posed again at every update.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

SHAPES = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
          int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
          int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
          int(mujoco.mjtGeom.mjGEOM_PLANE): "plane"}


@dataclass(frozen=True)
class SceneGeom:
    geom_id: int
    name: str  # the view's node name: unique, and a path element
    shape: str  # a value of SHAPES
    size: tuple[float, float, float]  # MuJoCo's: half sizes, radius and half length, …
    rgba: tuple[float, float, float, float]
    moves: bool  # its body is not welded to the world
    position: tuple[float, float, float]  # where the model puts it at rest
    wxyz: tuple[float, float, float, float]


def task_geoms(model: mujoco.MjModel, robot_bodies: Collection[str]) -> list[SceneGeom]:
    """The geoms of ``model`` that are not the robot's (its links are ``robot_bodies``), in
    their places at the model's rest state, in a shape the view can draw."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    geoms = []
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        shape = SHAPES.get(int(model.geom_type[g]))
        if shape is None or model.body(body).name in robot_bodies or model.geom_rgba[g][3] == 0:
            continue
        name = model.geom(g).name or f"geom{g}"
        geoms.append(SceneGeom(
            g, f"g{g}_{name}", shape, tuple(float(v) for v in model.geom_size[g]),  # type: ignore[arg-type]
            tuple(float(v) for v in model.geom_rgba[g]),  # type: ignore[arg-type]
            int(model.body_weldid[body]) != 0,
            tuple(float(v) for v in data.geom_xpos[g]),  # type: ignore[arg-type]
            _wxyz(data.geom_xmat[g])))
    return geoms


def geom_poses(data: mujoco.MjData, geoms: Sequence[SceneGeom]
               ) -> list[tuple[np.ndarray, tuple[float, float, float, float]]]:
    """Where ``geoms`` are in ``data`` now: position and orientation (w, x, y, z)."""
    return [(np.array(data.geom_xpos[g.geom_id]), _wxyz(data.geom_xmat[g.geom_id]))
            for g in geoms]


def _wxyz(xmat: np.ndarray) -> tuple[float, float, float, float]:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(xmat, dtype=np.float64))
    return (float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3]))


def mesh(geom: SceneGeom) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of ``geom`` in its own frame, as MuJoCo sizes it (a cylinder or
    capsule along its z axis). A plane is drawn as a floor 10 m across."""
    import trimesh

    sx, sy, sz = geom.size
    if geom.shape == "box":
        made = trimesh.creation.box(extents=(2 * sx, 2 * sy, 2 * sz))
    elif geom.shape == "sphere":
        made = trimesh.creation.icosphere(subdivisions=2, radius=sx)
    elif geom.shape == "cylinder":
        made = trimesh.creation.cylinder(radius=sx, height=2 * sy, sections=24)
    elif geom.shape == "capsule":
        made = trimesh.creation.capsule(radius=sx, height=2 * sy, count=(12, 12))
    else:  # a plane: MuJoCo's size 0 means infinite
        half = (sx or 5.0, sy or 5.0)
        made = trimesh.creation.box(extents=(2 * half[0], 2 * half[1], 0.002))
        made.apply_translation((0, 0, -0.001))  # its top face at the plane
    return np.asarray(made.vertices, np.float32), np.asarray(made.faces, np.uint32)


def workspace(geoms: Sequence[SceneGeom], *also: Sequence[float]
              ) -> tuple[np.ndarray, float] | None:
    """Centre and radius of the task's things (planes aside) and the points ``also`` (the
    robot): what the camera looks at."""
    points = np.array([*(g.position for g in geoms if g.shape != "plane"), *also])
    if not len(points):
        return None
    low, high = points.min(axis=0), points.max(axis=0)
    return (low + high) / 2, float(np.linalg.norm(high - low) / 2)
