"""Ground-truth shapes of a LIBERO scene for display: object points in their own frames and
the table top."""

from __future__ import annotations

import numpy as np


def _in_workspace(scene, points: np.ndarray, reach: float = 1.0) -> bool:
    """Whether an object lies within `reach` (m, horizontally) of the gripper: layouts park the
    objects they leave out metres away."""
    return bool(np.linalg.norm(points.mean(axis=0)[:2] - scene.X_WE().translation[:2]) < reach)


def object_points(scene, names=None, *, max_points: int = 1500, seed: int = 0) -> dict:
    """name -> (N, 3) points on the object's visual geoms in its own frame O (at most
    `max_points`, a fixed random subset). Needs a scene that has been reset."""
    rng = np.random.default_rng(seed)
    out = {}
    for name in names if names is not None else scene.movable_object_names:
        p_W = scene.geometry_points(name, collision_only=False)
        if len(p_W) == 0 or not _in_workspace(scene, p_W):
            continue
        if len(p_W) > max_points:
            p_W = p_W[rng.choice(len(p_W), max_points, replace=False)]
        X_WO = scene.object_pose(name)
        out[name] = (p_W - X_WO.translation) @ X_WO.rotation  # each row R_OW (p_W - p_WO)
    return out


def table_top(scene, *, margin: float = 0.15, thickness: float = 0.04):
    """(lower, upper) corners in W of a slab under the movable objects: its top at their lowest
    point, its footprint theirs grown by `margin`. A display hint, not the arena's geometry."""
    clouds = [scene.geometry_points(name) for name in scene.movable_object_names]
    clouds = [cloud for cloud in clouds if len(cloud)]
    points = np.concatenate([cloud for cloud in clouds if _in_workspace(scene, cloud)])
    lower, upper = points.min(axis=0), points.max(axis=0)
    top = lower[2]
    return (
        np.array([lower[0] - margin, lower[1] - margin, top - thickness]),
        np.array([upper[0] + margin, upper[1] + margin, top]),
    )
