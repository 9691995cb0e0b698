"""The end-effector ellipsoid from the robot state, taller while it carries an object."""

from __future__ import annotations

import functools

import numpy as np

from knows_drake.geometry import Ellipsoid
from knows_drake.sim.panda import PANDA_GRIPPER_CENTER_E, PANDA_GRIPPER_SEMI_AXES

OPEN_GRIPPER_OPENING = 0.075  # m between the fingers: wider means open, holding nothing
EMPTY_GRIPPER_OPENING = 0.003  # m: closer means closed on nothing
CARRY_REACH = 0.12  # m: a held object's centre lies within this of the grip point


def end_effector_shape(
    carried: tuple[float, float] | None = None,
    *,
    semi_axes=PANDA_GRIPPER_SEMI_AXES,
    p_EC=PANDA_GRIPPER_CENTER_E,
) -> np.ndarray:
    """[a_x, a_y, a_z, p_EC] of the end-effector ellipsoid in E (axes along E's, as the filter
    takes it): by default the calibrated Panda one (encloses the hand and both fingers at any
    opening; tests/test_ground_truth.py).

    `carried = (half_width, length)` describes a held object as a box reaching `length` beyond
    the grip point along E's +z (out of the gripper) and `half_width` to each side; the ellipsoid
    then encloses the default one and that box (the smallest such with the default's x/y ratio).
    """
    semi_axes = tuple(float(a) for a in semi_axes)
    p_EC = tuple(float(x) for x in p_EC)
    if carried is None:
        return np.array([*semi_axes, *p_EC])
    half_width, length = (float(x) for x in carried)
    if not (half_width > 0 and length > 0 and np.isfinite(half_width + length)):
        raise ValueError(f"carried (half_width, length) must be positive, got {carried}")
    # Rounded up to whole centimetres: a slowly varying estimate reuses the cached fit, and
    # rounding up only adds room.
    return _carrying_shape(
        semi_axes, p_EC, np.ceil(half_width * 100) / 100, np.ceil(length * 100) / 100
    ).copy()


def end_effector_ellipsoid(R_WE, p_WE, *, carried=None, **shape) -> Ellipsoid:
    """The end-effector ellipsoid in W (see `end_effector_shape`)."""
    ee = end_effector_shape(carried, **shape)
    R_WE = np.asarray(R_WE, dtype=float)
    return Ellipsoid(np.asarray(p_WE, dtype=float) + R_WE @ ee[3:], R_WE, ee[:3])


@functools.lru_cache(maxsize=256)
def _carrying_shape(semi_axes, p_EC, half_width, length) -> np.ndarray:
    """The smallest axis-aligned ellipsoid (grid search over its centre height, z semi-axis and
    x semi-axis; y follows) enclosing the default ellipsoid's surface and the carried box."""
    a = np.array(semi_axes)
    c = np.array(p_EC)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(800, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    w = half_width
    box = np.array([[x, y, z] for x in (-w, w) for y in (-w, w) for z in (0.0, length)])
    points = np.concatenate([c + directions * a * 1.01, box]) - [c[0], c[1], 0.0]
    x2, y2 = points[:, 0] ** 2, points[:, 1] ** 2
    best = (np.inf, None)
    for centre_z in np.linspace(points[:, 2].min(), points[:, 2].max(), 21)[1:-1]:
        reach = np.abs(points[:, 2] - centre_z).max()
        for a_z in reach * np.linspace(1.01, 2.0, 25):
            room = 1.0 - ((points[:, 2] - centre_z) / a_z) ** 2  # (P,)
            a_x = np.sqrt(x2.max() / room.min()) * np.linspace(1.0, 3.0, 25)  # (X,)
            left = room[None, :] - x2[None, :] / a_x[:, None] ** 2  # (X, P)
            feasible = np.all(left > 0, axis=1)
            if not feasible.any():
                continue
            a_y = np.sqrt((y2[None, :] / np.where(left > 0, left, np.nan)).max(axis=1))
            volume = np.where(feasible, a_x * a_y * a_z, np.inf)
            i = int(np.argmin(volume))
            if volume[i] < best[0]:
                best = (volume[i], (a_x[i], a_y[i], a_z, centre_z))
    a_x, a_y, a_z, centre_z = best[1]
    return np.array([a_x, a_y, a_z, c[0], c[1], centre_z])


def carried_extent(R_WE, p_WE, finger_qpos, ellipsoid: Ellipsoid | None):
    """(half_width, length) of the object the gripper holds, from the robot state and that
    object's tracked ellipsoid; None when it holds nothing (fingers open, or closed on
    nothing) or the ellipsoid is not at the fingers."""
    if ellipsoid is None:
        return None
    opening = float(np.sum(np.abs(finger_qpos)))
    if not EMPTY_GRIPPER_OPENING < opening < OPEN_GRIPPER_OPENING:
        return None
    R_WE, p_WE = np.asarray(R_WE, dtype=float), np.asarray(p_WE, dtype=float)
    offset_E = R_WE.T @ (ellipsoid.center - p_WE)
    if np.linalg.norm(offset_E) > CARRY_REACH:
        return None
    Q_E = R_WE.T @ ellipsoid.shape_matrix @ R_WE
    length = offset_E[2] + np.sqrt(Q_E[2, 2])  # how far it reaches along E's +z
    half_width = max(abs(offset_E[i]) + np.sqrt(Q_E[i, i]) for i in (0, 1))
    return (float(half_width), float(length)) if length > 0 else None
