"""Compiled (numba) kernels for the CBF-QP's per-step arithmetic.

For the filter's small arrays (a handful of obstacles) each numpy call costs microseconds of
dispatch, and the step needs about a hundred of them; these loops do the same arithmetic in one
call each: input checks, the linearised rows, each normal's ascent to the best separating plane
(the certificate) and the exact projection of the held-rotation re-solve.
`knows_drake.cbf.barrier.evaluate_barriers` and `max_barrier` are the readable references that
the tests compare them with.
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


# --- the exact certificate ---------------------------------------------------------------------


@njit(cache=True)
def _subtract_support(Q, n, g, H):
    """Subtracts the support s = sqrt(n' Q n), its gradient Q n / s and its Hessian
    Q / s - (Q n)(Q n)' / s^3 from h's, g and H; returns s."""
    q0 = Q[0, 0] * n[0] + Q[0, 1] * n[1] + Q[0, 2] * n[2]
    q1 = Q[1, 0] * n[0] + Q[1, 1] * n[1] + Q[1, 2] * n[2]
    q2 = Q[2, 0] * n[0] + Q[2, 1] * n[1] + Q[2, 2] * n[2]
    s = max(np.sqrt(max(n[0] * q0 + n[1] * q1 + n[2] * q2, 0.0)), 1e-12)
    g[0] -= q0 / s
    g[1] -= q1 / s
    g[2] -= q2 / s
    s3 = s * s * s
    for k in range(3):
        qk = q0 if k == 0 else (q1 if k == 1 else q2)
        H[k, 0] -= Q[k, 0] / s - qk * q0 / s3
        H[k, 1] -= Q[k, 1] / s - qk * q1 / s3
        H[k, 2] -= Q[k, 2] / s - qk * q2 / s3
    return s


@njit(cache=True)
def _barrier_and_derivatives(n, d, Q_R, Q_O, g, H):
    """h(n) = n . d - sqrt(n' Q_R n) - sqrt(n' Q_O n) for a unit n; fills its gradient g and
    Hessian H (in R^3, before restricting to the sphere)."""
    for k in range(3):
        g[k] = d[k]
        for i in range(3):
            H[k, i] = 0.0
    f = n[0] * d[0] + n[1] * d[1] + n[2] * d[2]
    f -= _subtract_support(Q_R, n, g, H)
    f -= _subtract_support(Q_O, n, g, H)
    return f


@njit(cache=True)
def _support(Q, n):
    q0 = Q[0, 0] * n[0] + Q[0, 1] * n[1] + Q[0, 2] * n[2]
    q1 = Q[1, 0] * n[0] + Q[1, 1] * n[1] + Q[1, 2] * n[2]
    q2 = Q[2, 0] * n[0] + Q[2, 1] * n[1] + Q[2, 2] * n[2]
    return max(np.sqrt(max(n[0] * q0 + n[1] * q1 + n[2] * q2, 0.0)), 1e-12)


@njit(cache=True)
def _barrier_only(n, d, Q_R, Q_O):
    return n[0] * d[0] + n[1] * d[1] + n[2] * d[2] - _support(Q_R, n) - _support(Q_O, n)


@njit(cache=True)
def _unit_into(a0, a1, a2, out):
    """out = a / |a| (scaled first, so that no square overflows); False for a zero or
    non-finite a."""
    s = max(abs(a0), abs(a1), abs(a2))
    if not (s > 0.0 and s < np.inf):
        return False
    a0, a1, a2 = a0 / s, a1 / s, a2 / s
    norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    out[0], out[1], out[2] = a0 / norm, a1 / norm, a2 / norm
    return True


@njit(cache=True)
def best_normal(start, d, Q_R, Q_O, target, max_iterations, n):
    """Ascends h over unit normals from `start` (Newton's method on the sphere with a
    backtracking line search); writes the normal into n and returns h(n).

    Every iterate is a unit normal, so the h returned is a valid lower bound of max h, the
    signed distance between the ellipsoids (translational penetration depth when negative),
    whether or not the ascent converged. Stops early once h >= target.
    """
    scratch = np.empty((7, 3))
    return _best_normal(start, d, Q_R, Q_O, target, max_iterations, n, scratch)


@njit(cache=True)
def _best_normal(start, d, Q_R, Q_O, target, max_iterations, n, scratch):
    """best_normal with its work arrays in `scratch` (7, 3), which callers looping over many
    pairs allocate once (allocations took about a third of its time)."""
    g, trial, t1, t2, H = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4:7]
    if not _unit_into(start[0], start[1], start[2], n) and not _unit_into(d[0], d[1], d[2], n):
        n[0], n[1], n[2] = 0.0, 0.0, 1.0
    f = _barrier_and_derivatives(n, d, Q_R, Q_O, g, H)
    for _ in range(max_iterations):
        if f >= target:
            break
        # An orthonormal basis (t1, t2) of the tangent plane at n.
        k = 0
        if abs(n[1]) < abs(n[k]):
            k = 1
        if abs(n[2]) < abs(n[k]):
            k = 2
        e0 = 1.0 if k == 0 else 0.0
        e1 = 1.0 if k == 1 else 0.0
        e2 = 1.0 if k == 2 else 0.0
        t1[0] = n[1] * e2 - n[2] * e1
        t1[1] = n[2] * e0 - n[0] * e2
        t1[2] = n[0] * e1 - n[1] * e0
        t1_norm = np.sqrt(t1[0] ** 2 + t1[1] ** 2 + t1[2] ** 2)
        t1[0] /= t1_norm
        t1[1] /= t1_norm
        t1[2] /= t1_norm
        t2[0] = n[1] * t1[2] - n[2] * t1[1]
        t2[1] = n[2] * t1[0] - n[0] * t1[2]
        t2[2] = n[0] * t1[1] - n[1] * t1[0]
        r1 = t1[0] * g[0] + t1[1] * g[1] + t1[2] * g[2]
        r2 = t2[0] * g[0] + t2[1] * g[1] + t2[2] * g[2]
        gradient_norm = np.sqrt(r1 * r1 + r2 * r2)
        if gradient_norm < 1e-10:  # h then within ~1e-18 m of its maximum along the sphere
            break
        # M = -(Riemannian Hessian) = -P (H - f I) P on the tangent plane; positive definite
        # where h > 0 (H is negative semidefinite), shifted where it is not.
        m11, m22, m12 = f, f, 0.0
        for i in range(3):
            for j in range(3):
                m11 -= t1[i] * H[i, j] * t1[j]
                m22 -= t2[i] * H[i, j] * t2[j]
                m12 -= t1[i] * H[i, j] * t2[j]
        half_trace, half_gap = 0.5 * (m11 + m22), 0.5 * (m11 - m22)
        smallest = half_trace - np.sqrt(half_gap * half_gap + m12 * m12)
        floor = 1e-3 * gradient_norm + 1e-12
        if smallest < floor:
            m11 += floor - smallest
            m22 += floor - smallest
        det = m11 * m22 - m12 * m12
        s1 = (m22 * r1 - m12 * r2) / det
        s2 = (m11 * r2 - m12 * r1) / det
        length = np.sqrt(s1 * s1 + s2 * s2)
        if length > 0.5:  # at most ~0.5 rad per iteration
            s1 *= 0.5 / length
            s2 *= 0.5 / length
        slope = r1 * s1 + r2 * s2
        alpha, accepted, f_trial = 1.0, False, f
        for _ in range(40):
            if not _unit_into(
                n[0] + alpha * (s1 * t1[0] + s2 * t2[0]),
                n[1] + alpha * (s1 * t1[1] + s2 * t2[1]),
                n[2] + alpha * (s1 * t1[2] + s2 * t2[2]),
                trial,
            ):
                break
            f_trial = _barrier_only(trial, d, Q_R, Q_O)
            if f_trial > f + 1e-4 * alpha * slope:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            if f_trial > f:  # no sufficient increase, but still an increase: keep it
                n[0], n[1], n[2] = trial[0], trial[1], trial[2]
                f = _barrier_and_derivatives(n, d, Q_R, Q_O, g, H)
            break
        n[0], n[1], n[2] = trial[0], trial[1], trial[2]
        f = _barrier_and_derivatives(n, d, Q_R, Q_O, g, H)
    return f


@njit(cache=True)
def best_normals(c_R, Q_R, centers, shapes, starts, targets, max_iterations, multistart, n, h):
    """best_normal for every obstacle j (obstacle centre centers[j], shape shapes[j]), from
    starts[j] until h >= targets[j]. With `multistart`, an obstacle whose ascent ends below
    zero (overlapping, or a poor start) is also ascended from c_R - c_O and the six axis
    directions, keeping the best. Fills n (m, 3) and h (m,)."""
    d = np.empty(3)
    candidate = np.empty(3)
    start = np.empty(3)
    scratch = np.empty((7, 3))
    for j in range(centers.shape[0]):
        for k in range(3):
            d[k] = c_R[k] - centers[j, k]
        h[j] = _best_normal(starts[j], d, Q_R, shapes[j], targets[j], max_iterations, n[j], scratch)
        if multistart and h[j] < 0.0 and h[j] < targets[j]:
            for s in range(7):
                for k in range(3):
                    start[k] = d[k] if s == 0 else 0.0
                if s > 0:
                    start[(s - 1) // 2] = 1.0 if s % 2 == 1 else -1.0
                value = _best_normal(
                    start, d, Q_R, shapes[j], targets[j], max_iterations, candidate, scratch
                )
                if value > h[j]:
                    h[j] = value
                    for k in range(3):
                        n[j, k] = candidate[k]
    return h


PROJECTION_SOLVED, PROJECTION_INFEASIBLE, PROJECTION_FAILED = 0, 1, 2


@njit(cache=True)
def projection_qp(x0, C, d, x):
    """min |x - x0|^2 subject to C x >= d, by Goldfarb and Idnani's dual active-set method (the
    Hessian is the identity, so the primal step is a projection onto the active rows' null
    space). Exact up to rounding and finite for the few variables of the filter's re-solves.

    Writes x; returns PROJECTION_SOLVED, PROJECTION_INFEASIBLE (a row that no step along the
    active rows' null space can satisfy and no active row can be released for), or
    PROJECTION_FAILED (iteration limit: numerical trouble).
    """
    n, k = x0.shape[0], C.shape[0]
    for i in range(n):
        x[i] = x0[i]
    active = np.empty(n, dtype=np.int64)
    u = np.zeros(n)
    na = 0
    r = np.zeros(n)
    z = np.empty(n)
    for _ in range(20 * (k + n)):
        # The most violated row, if any.
        p, worst = -1, -1e-12
        for i in range(k):
            s = -d[i]
            for j in range(n):
                s += C[i, j] * x[j]
            if s < worst:
                p, worst = i, s
        if p < 0:
            return PROJECTION_SOLVED
        u_p = 0.0
        norm_p = 0.0
        for j in range(n):
            norm_p += C[p, j] * C[p, j]
        added = False
        for _ in range(4 * n + 4):
            # Dual direction r = (N N^T)^-1 N n_p, primal direction z = n_p - N^T r.
            for j in range(n):
                z[j] = C[p, j]
            if na > 0:
                G = np.empty((na, na))
                b = np.empty(na)
                for a in range(na):
                    b[a] = 0.0
                    for j in range(n):
                        b[a] += C[active[a], j] * C[p, j]
                    for c in range(na):
                        g = 0.0
                        for j in range(n):
                            g += C[active[a], j] * C[active[c], j]
                        G[a, c] = g
                solution = np.linalg.solve(G, b)
                for a in range(na):
                    r[a] = solution[a]
                    for j in range(n):
                        z[j] -= solution[a] * C[active[a], j]
            z_norm2 = 0.0
            for j in range(n):
                z_norm2 += z[j] * z[j]
            # The largest dual step before an active row's multiplier reaches zero.
            t1, drop = np.inf, -1
            for a in range(na):
                if r[a] > 1e-14 and u[a] / r[a] < t1:
                    t1, drop = u[a] / r[a], a
            s_p = -d[p]
            for j in range(n):
                s_p += C[p, j] * x[j]
            t2 = -s_p / z_norm2 if z_norm2 > 1e-14 * norm_p else np.inf
            t = min(t1, t2)
            if t == np.inf:
                return PROJECTION_INFEASIBLE
            if t2 < np.inf:
                for j in range(n):
                    x[j] += t * z[j]
            for a in range(na):
                u[a] -= t * r[a]
            u_p += t
            if t2 <= t1:  # row p becomes active
                active[na] = p
                u[na] = u_p
                na += 1
                added = True
                break
            # Release the active row whose multiplier reached zero, then step again.
            for a in range(drop, na - 1):
                active[a] = active[a + 1]
                u[a] = u[a + 1]
            na -= 1
        if not added:
            return PROJECTION_FAILED
    return PROJECTION_FAILED


@njit(cache=True)
def step_qp(A, b, D, x_nominal, box_lo, box_hi, rotation, max_added_rotation, scale_weight, x):
    """The filter's step QP, min sum_k (x_k - x_nominal_k)^2 / D_k^2 subject to A x >= b,
    box_lo <= x <= box_hi and, where `rotation` (the policy's, 3) is given (its length is 3;
    empty otherwise), |x[3:6] - s rotation|_inf <= max_added_rotation for some s in [0, 1] with
    a pull of `scale_weight` (s - 1)^2 / 2 towards s = 1. Solved exactly by `projection_qp` in
    y = x / D and t = s sqrt(scale_weight / 2), where the Hessian is the identity.

    Writes x (the step); returns projection_qp's outcome."""
    n, k = x_nominal.shape[0], A.shape[0]
    trust = rotation.shape[0] == 3
    nv = n + 1 if trust else n
    rows = k + 2 * nv + (6 if trust else 0)
    C = np.zeros((rows, nv))
    d = np.empty(rows)
    y0 = np.empty(nv)
    root = np.sqrt(0.5 * scale_weight)
    for i in range(k):
        for j in range(n):
            C[i, j] = A[i, j] * D[j]
        d[i] = b[i]
    for j in range(n):
        y0[j] = x_nominal[j] / D[j]
        C[k + j, j] = 1.0
        d[k + j] = box_lo[j] / D[j]
        C[k + nv + j, j] = -1.0
        d[k + nv + j] = -box_hi[j] / D[j]
    if trust:
        y0[n] = root
        C[k + n, n] = 1.0
        d[k + n] = 0.0
        C[k + nv + n, n] = -1.0
        d[k + nv + n] = -root
        r = k + 2 * nv
        for a in range(3):  # +-(D_rot y_rot - rotation t / root) <= max_added_rotation
            C[r + a, 3 + a] = D[3 + a]
            C[r + a, n] = -rotation[a] / root
            d[r + a] = -max_added_rotation
            C[r + 3 + a, 3 + a] = -D[3 + a]
            C[r + 3 + a, n] = rotation[a] / root
            d[r + 3 + a] = -max_added_rotation
    y = np.empty(nv)
    outcome = projection_qp(y0, C, d, y)
    for j in range(n):
        x[j] = y[j] * D[j]
    return outcome


@njit(cache=True)
def part_best_normals(
    c_parts, Q_parts, centers, shapes, starts, targets, max_iterations, multistart, n, h
):
    """best_normals for every (part, obstacle) pair, part p's pairs at rows p * m ... p * m + m
    - 1 (m obstacles): part p's centre c_parts[p], shape Q_parts[p]."""
    m = centers.shape[0]
    d = np.empty(3)
    candidate = np.empty(3)
    start = np.empty(3)
    scratch = np.empty((7, 3))
    for p in range(c_parts.shape[0]):
        Q_R = Q_parts[p]
        for j in range(m):
            i = p * m + j
            for k in range(3):
                d[k] = c_parts[p, k] - centers[j, k]
            h[i] = _best_normal(
                starts[i], d, Q_R, shapes[j], targets[i], max_iterations, n[i], scratch
            )
            if multistart and h[i] < 0.0 and h[i] < targets[i]:
                for s in range(7):
                    for k in range(3):
                        start[k] = d[k] if s == 0 else 0.0
                    if s > 0:
                        start[(s - 1) // 2] = 1.0 if s % 2 == 1 else -1.0
                    value = _best_normal(
                        start, d, Q_R, shapes[j], targets[i], max_iterations, candidate, scratch
                    )
                    if value > h[i]:
                        h[i] = value
                        for k in range(3):
                            n[i, k] = candidate[k]
    return h


@njit(cache=True)
def _rodrigues(w0, w1, w2, R):
    """R = exp([w]x)."""
    angle = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if angle < 1e-12:
        for i in range(3):
            for k in range(3):
                R[i, k] = 1.0 if i == k else 0.0
        return
    k0, k1, k2 = w0 / angle, w1 / angle, w2 / angle
    s, c = np.sin(angle), 1.0 - np.cos(angle)
    R[0, 0] = 1.0 - c * (k1 * k1 + k2 * k2)
    R[1, 1] = 1.0 - c * (k0 * k0 + k2 * k2)
    R[2, 2] = 1.0 - c * (k0 * k0 + k1 * k1)
    R[0, 1] = -s * k2 + c * k0 * k1
    R[1, 0] = s * k2 + c * k0 * k1
    R[0, 2] = s * k1 + c * k0 * k2
    R[2, 0] = -s * k1 + c * k0 * k2
    R[1, 2] = -s * k0 + c * k1 * k2
    R[2, 1] = s * k0 + c * k1 * k2


@njit(cache=True)
def moved_parts(step, dc_guess, held, p_WE, R_WE, c, R, a, rigid, p_EC, R_EC, J, c_out, Q_out):
    """Every part's centre and shape matrix after the end-effector step (dc, dtheta): a rigid
    part exactly with E, the others by their motion Jacobians J (P, 6, 6). With `held`, the
    translation is left out of the centres (the step with dc = 0) and a non-rigid part's rotation
    is taken at (dc_guess, dtheta) instead."""
    R_step = np.empty((3, 3))
    _rodrigues(step[3], step[4], step[5], R_step)
    R_next = R_step @ R_WE
    R_part = np.empty((3, 3))
    R_turn = np.empty((3, 3))
    twist = np.empty(6)
    x = np.empty(6)
    for k in range(6):
        x[k] = step[k]
    if held:
        for k in range(3):
            x[k] = dc_guess[k]
    for p in range(c.shape[0]):
        if rigid[p]:
            offset = R_next @ p_EC[p]
            for k in range(3):
                c_out[p, k] = p_WE[k] + offset[k] + (0.0 if held else step[k])
            R_part[:, :] = R_next @ R_EC[p]
        else:
            for r in range(6):
                total = 0.0
                for k in range(6):
                    total += J[p, r, k] * x[k]
                twist[r] = total
            for r in range(3):
                moved = 0.0
                for k in range(3, 6):
                    moved += J[p, r, k] * step[k]
                if not held:
                    moved = twist[r]
                c_out[p, r] = c[p, r] + moved
            _rodrigues(twist[3], twist[4], twist[5], R_turn)
            R_part[:, :] = R_turn @ R[p]
        for i in range(3):
            for k in range(3):
                total = 0.0
                for r in range(3):
                    total += R_part[i, r] * a[p, r] * a[p, r] * R_part[k, r]
                Q_out[p, i, k] = total
