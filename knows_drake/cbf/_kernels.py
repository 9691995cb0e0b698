"""Compiled (numba) kernels for the CBF-QP's per-step arithmetic.

For the filter's small arrays (a handful of obstacles) each numpy call costs microseconds of
dispatch, and the step needs about a hundred of them; these loops do the same arithmetic in one
call each. `knows_drake.cbf.barrier.evaluate_barriers` is the readable numpy reference that the
tests compare them with.
"""

import numpy as np
from numba import njit

NOMINAL_NOT_FINITE, POSE_NOT_FINITE, NOT_A_ROTATION = 1, 2, 3
OBSTACLE_NOT_FINITE, OBSTACLE_DEGENERATE = 4, 5


@njit(cache=True)
def input_problem(nominal, p_WE, R_WE, packed, min_semi_axis):
    """(problem code, obstacle index) for the first problem found in the inputs, or (0, 0).

    packed rows: centre (3), semi-axes (3), velocity (3), shape matrix (9).
    """
    for k in range(nominal.shape[0]):
        if not np.isfinite(nominal[k]):
            return NOMINAL_NOT_FINITE, 0
    for k in range(3):
        if not np.isfinite(p_WE[k]):
            return POSE_NOT_FINITE, 0
        for i in range(3):
            if not np.isfinite(R_WE[k, i]):
                return POSE_NOT_FINITE, 0
    for i in range(3):  # R^T R = I
        for k in range(3):
            dot = R_WE[0, i] * R_WE[0, k] + R_WE[1, i] * R_WE[1, k] + R_WE[2, i] * R_WE[2, k]
            if abs(dot - (1.0 if i == k else 0.0)) > 1e-4:
                return NOT_A_ROTATION, 0
    for j in range(packed.shape[0]):
        for k in range(packed.shape[1]):
            if not np.isfinite(packed[j, k]):
                return OBSTACLE_NOT_FINITE, j
        if min(packed[j, 3], packed[j, 4], packed[j, 5]) < min_semi_axis:
            return OBSTACLE_DEGENERATE, j
    return 0, 0


@njit(cache=True)
def cbf_rows(
    c_R,
    Q_R,
    lever_arm,
    centers,
    shapes,
    velocities,
    remembered,
    gamma,
    margin,
    time_step,
    use_velocity,
    n,
    h,
    row_action,
    grad_normal,
    lower,
):
    """Fills n, h, row_action (m, 6), grad_normal (m, 3) and lower (m,) for every obstacle.

    `remembered` holds the last step's normals (NaN rows where there is none); a missing or
    degenerate normal starts along c_R - c_O (+z if the centres coincide). Returns False if any
    output is not finite.
    """
    finite = True
    for j in range(centers.shape[0]):
        d0, d1, d2 = c_R[0] - centers[j, 0], c_R[1] - centers[j, 1], c_R[2] - centers[j, 2]
        a0, a1, a2 = remembered[j, 0], remembered[j, 1], remembered[j, 2]
        norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if not norm > 1e-9:  # also NaN
            a0, a1, a2 = d0, d1, d2
            norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if norm < 1e-9:
                a0, a1, a2, norm = 0.0, 0.0, 1.0, 1.0
        n0, n1, n2 = a0 / norm, a1 / norm, a2 / norm
        n[j, 0], n[j, 1], n[j, 2] = n0, n1, n2
        # Q n for both ellipsoids and their supports sqrt(n' Q n).
        r0 = Q_R[0, 0] * n0 + Q_R[0, 1] * n1 + Q_R[0, 2] * n2
        r1 = Q_R[1, 0] * n0 + Q_R[1, 1] * n1 + Q_R[1, 2] * n2
        r2 = Q_R[2, 0] * n0 + Q_R[2, 1] * n1 + Q_R[2, 2] * n2
        o0 = shapes[j, 0, 0] * n0 + shapes[j, 0, 1] * n1 + shapes[j, 0, 2] * n2
        o1 = shapes[j, 1, 0] * n0 + shapes[j, 1, 1] * n1 + shapes[j, 1, 2] * n2
        o2 = shapes[j, 2, 0] * n0 + shapes[j, 2, 1] * n1 + shapes[j, 2, 2] * n2
        support_R = max(np.sqrt(max(n0 * r0 + n1 * r1 + n2 * r2, 0.0)), 1e-12)
        support_O = max(np.sqrt(max(n0 * o0 + n1 * o1 + n2 * o2, 0.0)), 1e-12)
        h[j] = n0 * d0 + n1 * d1 + n2 * d2 - support_R - support_O - margin
        # dh/dtheta = n x (Q_R n) / support_R + r x n.
        l0, l1, l2 = lever_arm[0], lever_arm[1], lever_arm[2]
        row_action[j, 0], row_action[j, 1], row_action[j, 2] = n0, n1, n2
        row_action[j, 3] = (n1 * r2 - n2 * r1) / support_R + (l1 * n2 - l2 * n1)
        row_action[j, 4] = (n2 * r0 - n0 * r2) / support_R + (l2 * n0 - l0 * n2)
        row_action[j, 5] = (n0 * r1 - n1 * r0) / support_R + (l0 * n1 - l1 * n0)
        # dh/dn, with the margin as margin |n| (its gradient is radial).
        grad_normal[j, 0] = d0 - r0 / support_R - o0 / support_O - margin * n0
        grad_normal[j, 1] = d1 - r1 / support_R - o1 / support_O - margin * n1
        grad_normal[j, 2] = d2 - r2 / support_R - o2 / support_O - margin * n2
        lower[j] = -gamma * h[j]
        if use_velocity:  # h depends on c_O through -n . c_O; the obstacle moves by v dt
            lower[j] += (
                n0 * velocities[j, 0] + n1 * velocities[j, 1] + n2 * velocities[j, 2]
            ) * time_step
        for k in range(6):
            finite = finite and np.isfinite(row_action[j, k])
        for k in range(3):
            finite = finite and np.isfinite(grad_normal[j, k])
        finite = finite and np.isfinite(lower[j])
    return finite


@njit(cache=True)
def nominal_is_safe(row_action, x_nominal, lower):
    for j in range(row_action.shape[0]):
        lhs = 0.0
        for k in range(6):
            lhs += row_action[j, k] * x_nominal[k]
        if lhs < lower[j]:
            return False
    return True


@njit(cache=True)
def renormalised(n, increments):
    """(n_j + dn_j) / |n_j + dn_j| per row (n_j where that is degenerate)."""
    out = np.empty_like(n)
    for j in range(n.shape[0]):
        a0, a1, a2 = (
            n[j, 0] + increments[j, 0],
            n[j, 1] + increments[j, 1],
            n[j, 2] + increments[j, 2],
        )
        norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if norm > 1e-9:
            out[j, 0], out[j, 1], out[j, 2] = a0 / norm, a1 / norm, a2 / norm
        else:
            out[j, 0], out[j, 1], out[j, 2] = n[j, 0], n[j, 1], n[j, 2]
    return out


@njit(cache=True)
def tangent_ascent_steps(n, grad_normal, gain, bound):
    """gain times the tangent part of grad_n h per row, scaled (as a whole) into the box."""
    out = np.empty_like(n)
    for j in range(n.shape[0]):
        radial = (
            n[j, 0] * grad_normal[j, 0] + n[j, 1] * grad_normal[j, 1] + n[j, 2] * grad_normal[j, 2]
        )
        largest = 0.0
        for k in range(3):
            out[j, k] = gain * (grad_normal[j, k] - radial * n[j, k])
            largest = max(largest, abs(out[j, k]))
        if largest > bound:
            for k in range(3):
                out[j, k] *= bound / largest
    return out


@njit(cache=True)
def check_solution(A, x, lower_rows, upper_box, m):
    """Row slack of the m CBF rows, and the largest violation of any row, tangency row or bound.
    Also clips x into the box in place."""
    slack = np.empty(m)
    violation = 0.0
    for i in range(A.shape[0]):
        value = 0.0
        for k in range(A.shape[1]):
            value += A[i, k] * x[k]
        if i < m:
            slack[i] = value - lower_rows[i]
            violation = max(violation, -slack[i])
        else:
            violation = max(violation, abs(value))
    for k in range(x.shape[0]):
        violation = max(violation, abs(x[k]) - upper_box[k])
        x[k] = min(max(x[k], -upper_box[k]), upper_box[k])
    return slack, violation


@njit(cache=True)
def fill_program(
    A,
    linear_cost,
    lower_rows,
    row_action,
    grad_normal,
    n,
    lower,
    x_nominal,
    hessian_head,
    ascent_weight,
):
    """Writes this step's coefficients into the program's arrays: A's m CBF rows (action part
    and the obstacle's own normal block) and m tangency rows, the CBF rows' lower bounds, and
    the linear cost (-H x_nominal on the action, -kappa grad_n h on the normals)."""
    m = row_action.shape[0]
    for j in range(m):
        for k in range(6):
            A[j, k] = row_action[j, k]
        for k in range(3):
            A[j, 6 + 3 * j + k] = grad_normal[j, k]
            A[m + j, 6 + 3 * j + k] = n[j, k]
            linear_cost[6 + 3 * j + k] = -ascent_weight * grad_normal[j, k]
        lower_rows[j] = lower[j]
    for k in range(6):
        linear_cost[k] = -hessian_head[k] * x_nominal[k]
