import numpy as np
import pytest
from hypothesis import given, settings
from pydrake.geometry.optimization import Hyperellipsoid

from knows_drake.cbf import barrier_value, evaluate_barrier, max_barrier
from knows_drake.cbf.barrier import evaluate_barriers
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import rotation_from_axis_angle

from .strategies import random_ellipsoid, seeds, unit


def to_hyperellipsoid(e: Ellipsoid) -> Hyperellipsoid:
    """Drake's {x : |A (x - c)| <= 1}, with A = diag(1/a) R^T."""
    return Hyperellipsoid(np.diag(1.0 / e.semi_axes) @ e.rotation.T, e.center)


def test_barrier_of_two_spheres_is_their_gap():
    a = Ellipsoid.sphere([0.5, 0, 0], 0.1)
    b = Ellipsoid.sphere([0, 0, 0], 0.2)
    assert barrier_value(a, b, [1, 0, 0]) == pytest.approx(0.2)
    h_star, n_star = max_barrier(a, b)
    assert h_star == pytest.approx(0.2, abs=1e-6)
    np.testing.assert_allclose(n_star, [1, 0, 0], atol=1e-4)


@settings(max_examples=200, deadline=None)
@given(seeds)
def test_gradients_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    robot, obstacle = random_ellipsoid(rng), random_ellipsoid(rng)
    n = unit(rng.normal(size=3))
    pivot = robot.center + rng.uniform(-0.05, 0.05, 3)
    g = evaluate_barrier(robot, obstacle, n, lever_arm=robot.center - pivot)
    step = 1e-6

    def h_after(robot_moved=robot, obstacle_moved=obstacle, normal=n):
        return barrier_value(robot_moved, obstacle_moved, normal)

    for k in range(3):
        e = np.eye(3)[k] * step
        dc = (h_after(robot.translated(e)) - h_after(robot.translated(-e))) / (2 * step)
        dn = (h_after(normal=n + e) - h_after(normal=n - e)) / (2 * step)
        dco = (
            h_after(obstacle_moved=obstacle.translated(e))
            - h_after(obstacle_moved=obstacle.translated(-e))
        ) / (2 * step)

        def rotated(sign, k=k):
            R = rotation_from_axis_angle(sign * np.eye(3)[k] * step)
            return Ellipsoid(
                pivot + R @ (robot.center - pivot), R @ robot.rotation, robot.semi_axes
            )

        dtheta = (h_after(rotated(+1)) - h_after(rotated(-1))) / (2 * step)
        assert g.grad_robot_center[k] == pytest.approx(dc, abs=1e-6)
        assert g.grad_normal[k] == pytest.approx(dn, abs=1e-6)
        assert g.grad_obstacle_center[k] == pytest.approx(dco, abs=1e-6)
        assert g.grad_robot_rotation[k] == pytest.approx(dtheta, abs=1e-6)


@settings(max_examples=300, deadline=None)
@given(seeds)
def test_sign_of_max_barrier_agrees_with_drake_intersection_test(seed):
    rng = np.random.default_rng(seed)
    robot, obstacle = random_ellipsoid(rng), random_ellipsoid(rng)
    h_star, n_star = max_barrier(robot, obstacle)
    assert np.linalg.norm(n_star) == pytest.approx(1.0)
    if abs(h_star) < 1e-4:  # touching to within solver accuracy: no sign to compare
        return
    intersects = to_hyperellipsoid(robot).IntersectsWith(to_hyperellipsoid(obstacle))
    assert intersects == (h_star < 0), f"h* = {h_star}"
    # When they are disjoint, every unit normal gives a lower bound on the maximum.
    for _ in range(5 if h_star > 0 else 0):
        assert barrier_value(robot, obstacle, unit(rng.normal(size=3))) <= h_star + 1e-6


def test_vectorised_barriers_match_single_evaluations(rng):
    robot = random_ellipsoid(rng)
    obstacles = [random_ellipsoid(rng) for _ in range(6)]
    normals = np.array([unit(rng.normal(size=3)) for _ in obstacles])
    lever = rng.normal(size=3) * 0.05
    h, grad_rotation, grad_normal = evaluate_barriers(
        robot.center,
        robot.shape_matrix,
        np.array([o.center for o in obstacles]),
        np.array([o.shape_matrix for o in obstacles]),
        normals,
        lever,
    )
    for j, obstacle in enumerate(obstacles):
        g = evaluate_barrier(robot, obstacle, normals[j], lever_arm=lever)
        assert h[j] == pytest.approx(g.h)
        np.testing.assert_allclose(grad_rotation[j], g.grad_robot_rotation, atol=1e-12)
        np.testing.assert_allclose(grad_normal[j], g.grad_normal, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_compiled_rows_match_the_numpy_reference(seed):
    from knows_drake.cbf import _kernels

    rng = np.random.default_rng(seed)
    robot = random_ellipsoid(rng)
    obstacles = [random_ellipsoid(rng) for _ in range(4)]
    normals = np.array([unit(rng.normal(size=3)) for _ in obstacles])
    normals[1] = np.nan  # no remembered normal: starts along c_R - c_O
    lever, velocities = rng.normal(size=3) * 0.05, rng.normal(size=(4, 3))
    gamma, margin, dt = 0.3, 0.004, 0.05
    m = len(obstacles)
    n, h, grad_normal = np.empty((m, 3)), np.empty(m), np.empty((m, 3))
    rows, lower = np.empty((m, 6)), np.empty(m)
    centers = np.array([o.center for o in obstacles])
    shapes = np.array([o.shape_matrix for o in obstacles])
    assert _kernels.cbf_rows(
        robot.center,
        robot.shape_matrix,
        lever,
        centers,
        shapes,
        velocities,
        normals,
        gamma,
        margin,
        dt,
        True,
        n,
        h,
        rows,
        grad_normal,
        lower,
    )
    expected_n = normals.copy()
    expected_n[1] = unit(robot.center - obstacles[1].center)
    np.testing.assert_allclose(n, expected_n, atol=1e-12)
    h_ref, grad_rotation_ref, grad_normal_ref = evaluate_barriers(
        robot.center, robot.shape_matrix, centers, shapes, expected_n, lever
    )
    np.testing.assert_allclose(h, h_ref - margin, atol=1e-12)
    np.testing.assert_allclose(rows[:, :3], expected_n, atol=1e-12)
    np.testing.assert_allclose(rows[:, 3:], grad_rotation_ref, atol=1e-12)
    np.testing.assert_allclose(grad_normal, grad_normal_ref - margin * expected_n, atol=1e-12)
    np.testing.assert_allclose(
        lower,
        -gamma * (h_ref - margin) + np.einsum("mi,mi->m", expected_n, velocities) * dt,
        atol=1e-12,
    )


@settings(max_examples=150, deadline=None)
@given(seeds)
def test_the_compiled_ascent_reaches_the_best_separating_plane(seed):
    from knows_drake.cbf import _kernels

    rng = np.random.default_rng(seed)
    robot = random_ellipsoid(rng)
    # Flat, elongated and large obstacles as well as round ones.
    obstacle = random_ellipsoid(rng, min_axis=1e-4 if seed % 3 == 0 else 0.02, max_axis=2.0)
    n, h = np.empty((1, 3)), np.empty(1)
    _kernels.best_normals(
        robot.center,
        robot.shape_matrix,
        obstacle.center[np.newaxis],
        obstacle.shape_matrix[np.newaxis],
        unit(rng.normal(size=(1, 3))),
        np.array([np.inf]),
        30,
        True,
        n,
        h,
    )
    assert np.linalg.norm(n[0]) == pytest.approx(1.0)
    # Whatever it reaches is h at a unit normal: a lower bound of the maximum.
    assert h[0] == pytest.approx(barrier_value(robot, obstacle, n[0]), abs=1e-12)
    h_star, _ = max_barrier(robot, obstacle)
    if h_star > 1e-4:  # separated: the SOCP's maximum, reached
        assert h[0] == pytest.approx(h_star, abs=1e-6)
        assert h[0] <= h_star + 1e-6


@settings(max_examples=150, deadline=None)
@given(seeds)
def test_the_projection_qp_matches_clarabel(seed):
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    from knows_drake.cbf import _kernels

    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 40))
    N = np.array([unit(v) for v in rng.normal(size=(m, 3))])
    lower = rng.uniform(-0.08, 0.01, m)
    x0 = rng.uniform(-0.05, 0.05, 3)
    C = np.vstack([N, np.eye(3), -np.eye(3)])
    d = np.concatenate([lower, np.full(6, -0.05)])
    x = np.empty(3)
    outcome = _kernels.projection_qp(x0, C, d, x)
    prog = MathematicalProgram()
    v = prog.NewContinuousVariables(3)
    prog.AddQuadraticCost(2 * np.eye(3), -2 * x0, 0, v, is_convex=True)
    prog.AddLinearConstraint(N, lower, np.full(m, np.inf), v)
    prog.AddBoundingBoxConstraint(-0.05, 0.05, v)
    reference = ClarabelSolver().Solve(prog)
    if not reference.is_success():
        assert outcome == _kernels.PROJECTION_INFEASIBLE
        return
    assert outcome == _kernels.PROJECTION_SOLVED
    assert (C @ x - d).min() >= -1e-10
    # As close to x0 as the interior-point solution (which may sit just outside the rows).
    assert np.sum((x - x0) ** 2) <= np.sum((reference.get_x_val() - x0) ** 2) + 1e-8
    np.testing.assert_allclose(x, reference.get_x_val(), atol=1e-4)
