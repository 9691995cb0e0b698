"""An ellipsoid-intersection test that shares nothing with the filter's barrier.

Two ellipsoids {x : (x - a)^T A^-1 (x - a) <= 1} and {x : (x - b)^T B^-1 (x - b) <= 1} (A, B the
shape matrices) are disjoint exactly when the separating function

    K(s) = 1 - (b - a)^T (A / (1 - s) + B / s)^-1 (b - a),    s in (0, 1),

takes a negative value somewhere (Gilitschenski and Hanebeck's overlap test). K is convex in s,
so its minimum is found by a bounded scalar minimisation (scipy), checked on a grid.
"""

import numpy as np
from scipy.optimize import minimize_scalar

_GRID = np.linspace(1e-4, 1.0 - 1e-4, 41)


def separating_function_minimum(a, A, b, B) -> float:
    """min over s in (0, 1) of K(s); negative: disjoint, positive: overlapping."""
    v = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)

    def K(s):
        return 1.0 - v @ np.linalg.solve(A / (1.0 - s) + B / s, v)

    grid = np.array([K(s) for s in _GRID])
    k = int(np.argmin(grid))
    lo, hi = _GRID[max(k - 1, 0)], _GRID[min(k + 1, len(_GRID) - 1)]
    if k == 0:
        lo = 1e-12
    if k == len(_GRID) - 1:
        hi = 1.0 - 1e-12
    best = minimize_scalar(K, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12})
    return float(min(grid[k], best.fun))


def intersects(robot, obstacle) -> bool:
    """Whether two knows_drake.geometry.Ellipsoid overlap (touching counts as overlap)."""
    reach = robot.semi_axes.max() + obstacle.semi_axes.max()
    if np.linalg.norm(robot.center - obstacle.center) > reach:
        return False  # bounding spheres apart
    return (
        separating_function_minimum(
            robot.center, robot.shape_matrix, obstacle.center, obstacle.shape_matrix
        )
        >= 0.0
    )


def penetration_depth_along(robot, obstacle, direction) -> float:
    """A sanity measure for reports: the overlap of the two ellipsoids' extents along a unit
    direction (positive where their projections overlap)."""
    n = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    gap = abs(n @ (robot.center - obstacle.center))
    return float(np.sqrt(n @ robot.shape_matrix @ n) + np.sqrt(n @ obstacle.shape_matrix @ n) - gap)
