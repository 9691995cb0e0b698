"""Analytic pinhole renderings of ellipsoids: exact depth, labels and colours, no simulator.

For testing perception (and segmenters) against known geometry: each pixel's ray is intersected
with every ellipsoid in closed form and the nearest hit wins.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from knows_drake.geometry import Ellipsoid
from knows_drake.perception.frames import CameraFrame
from knows_drake.perception.masks import ObjectMasks


def look_at(p_WC, p_WTarget, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """R_WC of an optical frame (+z forward, +y down) at p_WC looking at p_WTarget."""
    z = np.asarray(p_WTarget, float) - np.asarray(p_WC, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def pinhole(size: int, fovy_deg: float = 45.0) -> np.ndarray:
    focal = 0.5 * size / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])


def render(
    name: str,
    K: np.ndarray,
    R_WC: np.ndarray,
    p_WC: np.ndarray,
    size: int,
    objects: Sequence[tuple[str, Ellipsoid, tuple[int, int, int]]],
) -> tuple[CameraFrame, ObjectMasks]:
    """The frame (depth, rgb) and masks of `objects` = [(label, ellipsoid, rgb colour)]."""
    v, u = np.mgrid[0:size, 0:size].astype(float)
    rays_C = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_W = rays_C @ np.asarray(R_WC).T  # z-depth t along these rays: p = p_WC + t ray
    depth = np.full((size, size), np.inf)
    labels = np.full((size, size), -1, dtype=np.int32)
    rgb = np.full((size, size, 3), 90, dtype=np.uint8)
    for index, (_, ellipsoid, colour) in enumerate(objects):
        M = (ellipsoid.rotation / ellipsoid.semi_axes).T  # |M (p - c)| = 1 on the surface
        d = rays_W @ M.T
        o = M @ (np.asarray(p_WC) - ellipsoid.center)
        a = np.sum(d * d, -1)
        b = 2 * d @ o
        c = o @ o - 1.0
        disc = b * b - 4 * a * c
        hit = disc >= 0
        t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        nearer = hit & (t > 0) & (t < depth)
        depth[nearer] = t[nearer]
        labels[nearer] = index
        rgb[nearer] = colour
    frame = CameraFrame(name, depth.astype(np.float32), K, R_WC, p_WC, rgb=rgb)
    return frame, ObjectMasks(tuple(label for label, *_ in objects), labels)
