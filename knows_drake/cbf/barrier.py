"""The separating-hyperplane barrier between two ellipsoids (KNOWS appendix A).

For a normal n (pointing from the obstacle O towards the robot's ellipsoid R),

    h(n) = n^T (c_R - c_O) - sqrt(n^T Q_R n) - sqrt(n^T Q_O n).

h(n) > 0 means the plane with normal n strictly separates the two ellipsoids, so it certifies that
they are disjoint; max over unit n of h is positive exactly when they are disjoint. h is linear in
the centres, concave and positively homogeneous of degree one in n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knows_drake.geometry import Ellipsoid

_MIN_SUPPORT = 1e-12


@dataclass(frozen=True)
class BarrierEvaluation:
    """h and its closed-form gradients at one (R, O, n).

    Attributes:
        h: barrier value in metres (for a unit normal).
        grad_robot_center: dh/dc_R = n.
        grad_robot_rotation: dh/dtheta for a small rotation theta (world frame) of the robot's
            ellipsoid about the pivot given to `evaluate_barrier`:
            (n x Q_R n) / sqrt(n^T Q_R n) + r x n, with r the lever arm from pivot to centre.
        grad_normal: dh/dn = (c_R - c_O) - Q_R n / sqrt(n^T Q_R n) - Q_O n / sqrt(n^T Q_O n).
        grad_obstacle_center: dh/dc_O = -n.
    """

    h: float
    grad_robot_center: np.ndarray
    grad_robot_rotation: np.ndarray
    grad_normal: np.ndarray
    grad_obstacle_center: np.ndarray


def barrier_value(robot: Ellipsoid, obstacle: Ellipsoid, normal) -> float:
    n = np.asarray(normal, dtype=float)
    return float(n @ (robot.center - obstacle.center) - robot.support(n) - obstacle.support(n))


def evaluate_barrier(
    robot: Ellipsoid, obstacle: Ellipsoid, normal, lever_arm=None
) -> BarrierEvaluation:
    """Evaluates h(n) and its gradients for one obstacle.

    Args:
        robot: the robot's (end-effector) ellipsoid R.
        obstacle: the obstacle ellipsoid O.
        normal: n, any non-zero 3-vector (h is evaluated as given; pass a unit vector for h in
            metres).
        lever_arm: c_R minus the point the robot rotates about (zero when it rotates about the
            ellipsoid's own centre).
    """
    h, grad_rotation, grad_normal = evaluate_barriers(
        robot.center,
        robot.shape_matrix,
        obstacle.center[np.newaxis],
        obstacle.shape_matrix[np.newaxis],
        np.asarray(normal, dtype=float)[np.newaxis],
        lever_arm,
    )
    n = np.asarray(normal, dtype=float)
    return BarrierEvaluation(
        h=float(h[0]),
        grad_robot_center=n.copy(),
        grad_robot_rotation=grad_rotation[0],
        grad_normal=grad_normal[0],
        grad_obstacle_center=-n,
    )


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _skew(r: np.ndarray) -> np.ndarray:
    """[r]x, so that [r]x v = r x v."""
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def evaluate_barriers(
    robot_center,
    robot_shape_matrix,
    obstacle_centers,
    obstacle_shape_matrices,
    normals,
    lever_arm=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised h(n_j) and its gradients for m obstacles at once (the filter's hot path).

    Args:
        robot_center, robot_shape_matrix: c_R (3,) and Q_R (3, 3) of the robot's ellipsoid.
        obstacle_centers: c_O for each obstacle, shape (m, 3).
        obstacle_shape_matrices: Q_O for each obstacle, shape (m, 3, 3).
        normals: n_j, shape (m, 3).
        lever_arm: as in `evaluate_barrier`.

    Returns:
        h (m,), dh/dtheta (m, 3) and dh/dn (m, 3). dh/dc_R is n_j and dh/dc_O is -n_j.
    """
    n = np.asarray(normals, dtype=float)
    Q_R_n = n @ robot_shape_matrix  # Q_R is symmetric: rows are (Q_R n_j)^T
    Q_O_n = np.einsum("mij,mj->mi", obstacle_shape_matrices, n)
    support_R = np.maximum(np.sqrt(np.einsum("mi,mi->m", n, Q_R_n)), _MIN_SUPPORT)
    support_O = np.maximum(np.sqrt(np.einsum("mi,mi->m", n, Q_O_n)), _MIN_SUPPORT)
    d = robot_center - np.asarray(obstacle_centers, dtype=float)
    h = np.einsum("mi,mi->m", n, d) - support_R - support_O
    # Row-wise n_j x (Q_R n_j); np.cross is slow for small arrays.
    grad_rotation = np.einsum("ijk,mj,mk->mi", _LEVI_CIVITA, n, Q_R_n) / support_R[:, np.newaxis]
    if lever_arm is not None:
        grad_rotation += n @ _skew(np.asarray(lever_arm, dtype=float)).T  # rows r x n_j
    grad_normal = d - Q_R_n / support_R[:, np.newaxis] - Q_O_n / support_O[:, np.newaxis]
    return h, grad_rotation, grad_normal


def initial_normal(robot: Ellipsoid, obstacle: Ellipsoid) -> np.ndarray:
    """Along c_R - c_O (+z if the centres coincide): CbfQpConfig(initial_normal="centre")'s start,
    and the fallback where no separating hyperplane exists."""
    d = robot.center - obstacle.center
    norm = np.linalg.norm(d)
    if norm < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    return d / norm


def max_barrier(robot: Ellipsoid, obstacle: Ellipsoid) -> tuple[float, np.ndarray]:
    """max over unit n of h(n), and the maximising normal.

    Solved as the second-order cone program max n.d - s_R - s_O subject to |L_R^T n| <= s_R,
    |L_O^T n| <= s_O, |n| <= 1 (h is concave and homogeneous, so the unit ball gives the same sign
    and, when positive, the same maximiser as the unit sphere). When the ellipsoids intersect the
    ball's maximum is 0 at n = 0; the returned value is then h at the initial normal, which is
    negative but not the sphere's maximum. CbfQp starts each new obstacle's normal here.
    """
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    prog = MathematicalProgram()
    n = prog.NewContinuousVariables(3, "n")
    s = prog.NewContinuousVariables(2, "s")
    d = robot.center - obstacle.center
    for k, ellipsoid in enumerate((robot, obstacle)):
        L_T = np.diag(ellipsoid.semi_axes) @ ellipsoid.rotation.T  # |L^T n|^2 = n^T Q n
        # Lorentz cone: s_k >= |L^T n|.
        A = np.zeros((4, 5))
        A[0, 3 + k] = 1.0
        A[1:, :3] = L_T
        prog.AddLorentzConeConstraint(A, np.zeros(4), np.concatenate([n, s]))
    A_ball = np.zeros((4, 3))
    A_ball[1:, :] = np.eye(3)
    prog.AddLorentzConeConstraint(A_ball, np.array([1.0, 0, 0, 0]), n)
    prog.AddLinearCost(-np.concatenate([d, [-1.0, -1.0]]), 0.0, np.concatenate([n, s]))
    result = ClarabelSolver().Solve(prog)
    if not result.is_success():
        raise RuntimeError(f"max_barrier: Clarabel failed ({result.get_solution_result()})")
    n_star = result.GetSolution(n)
    norm = np.linalg.norm(n_star)
    n_unit = n_star / norm if norm > 1e-9 else initial_normal(robot, obstacle)
    return barrier_value(robot, obstacle, n_unit), n_unit


def separating_normal(robot: Ellipsoid, obstacle: Ellipsoid) -> np.ndarray:
    """A new obstacle's first normal: the best separating hyperplane's (max_barrier), or
    c_R - c_O where that gives the larger h. (Intersecting ellipsoids have no separating plane:
    the SOCP's maximiser is then n = 0 and the direction it returns is solver noise.) Raises
    RuntimeError if the SOCP fails."""
    h_best, n_best = max_barrier(robot, obstacle)
    n_centre = initial_normal(robot, obstacle)
    return n_best if h_best > barrier_value(robot, obstacle, n_centre) else n_centre
