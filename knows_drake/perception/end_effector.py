"""The end-effector ellipsoid from the robot state."""

import functools

import numpy as np

from knows_drake.benchmark.ground_truth import PANDA_GRIPPER_CENTER_E, PANDA_GRIPPER_SEMI_AXES
from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid


def end_effector_ellipsoid(
    R_WE,
    p_WE,
    *,
    semi_axes=PANDA_GRIPPER_SEMI_AXES,
    p_EC=PANDA_GRIPPER_CENTER_E,
    carried: tuple[float, float] | None = None,
) -> Ellipsoid:
    """The gripper's ellipsoid in W: by default the calibrated Panda one (encloses the hand and
    both fingers at any opening; tests/test_ground_truth.py).

    `carried = (half_width, length)` describes a held object as a box reaching `length` beyond
    the grip point along E's +z (out of the gripper) and `half_width` to each side: the result
    is then the minimum-volume ellipsoid of the gripper's and that box (taller than the default).
    """
    R_WE = np.asarray(R_WE, dtype=float)
    p_WE = np.asarray(p_WE, dtype=float)
    semi_axes = tuple(float(a) for a in semi_axes)
    p_EC = tuple(float(x) for x in p_EC)
    if carried is None:
        local = Ellipsoid(np.array(p_EC), np.eye(3), np.array(semi_axes))
    else:
        half_width, length = (float(x) for x in carried)
        if not (half_width > 0 and length > 0 and np.isfinite(half_width + length)):
            raise ValueError(f"carried (half_width, length) must be positive, got {carried}")
        local = _carrying_ellipsoid_E(semi_axes, p_EC, round(half_width, 4), round(length, 4))
    return Ellipsoid(p_WE + R_WE @ local.center, R_WE @ local.rotation, local.semi_axes)


@functools.lru_cache(maxsize=64)
def _carrying_ellipsoid_E(semi_axes, p_EC, half_width, length) -> Ellipsoid:
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    gripper = np.array(p_EC) + directions * np.array(semi_axes)
    w = half_width
    box = np.array([[x, y, z] for x in (-w, w) for y in (-w, w) for z in (0.0, length)])
    return fit_enclosing_ellipsoid(np.concatenate([gripper, box]))
