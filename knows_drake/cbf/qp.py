"""The CBF-QP safety filter (KNOWS appendix A), framework-free.

Each control step solves

    min   |dc - dc_nom|^2 + W |dtheta - dtheta_nom|^2
          + sum_j (rho |dn_j|^2 - kappa grad_n h_j . dn_j)
    s.t.  grad_c h_j . dc + grad_theta h_j . dtheta + grad_n h_j . dn_j >= -gamma h_j + n_j . v_j dt
          n_j . dn_j = 0, |dc|_inf <= 0.05 m, |dtheta|_inf <= 0.5 rad, |dn_j|_inf <= epsilon

over the end-effector translation dc, rotation dtheta (world frame, about the end-effector frame
origin) and one virtual-normal increment dn_j per obstacle. The rows are the first-order form of
the discrete-time condition h_{k+1} - h_k >= -gamma h_k for the separating-hyperplane barrier
h_j = h(n_j) between the end-effector ellipsoid and obstacle j; the last term accounts for the
obstacle's own motion v_j over one step. Each normal starts, when its obstacle is first seen, at
the best separating hyperplane's and persists between steps (renormalised after each solve), so
the hyperplane turns as the arm slides around an obstacle; the small reward
kappa for raising h keeps each normal near the best separating direction.

One MathematicalProgram is built per obstacle count, the first time that count is seen; after that
only its coefficients change from step to step. Anything that goes wrong (non-finite input,
degenerate ellipsoid, infeasible or failed solve, a solution that violates a row) yields an
emergency stop with the reason in the status, never an exception.
"""

# No `from __future__ import annotations` here: pydrake's YAML loader reads the dataclass
# field types, which must stay real types rather than strings.
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.solvers import MathematicalProgram, SolverInterface, SolverOptions

from knows_drake.cbf import _kernels
from knows_drake.cbf.actions import ACTION_SIZE, OscActionScaling, emergency_stop_action
from knows_drake.cbf.barrier import initial_normal, separating_normal
from knows_drake.cbf.solvers import make_solver
from knows_drake.geometry import Ellipsoid

logger = logging.getLogger(__name__)

_TRANSLATION = slice(0, 3)
_ROTATION = slice(3, 6)
_ACTION_DOFS = 6
_NO_NORMAL = np.full(3, np.nan)


@dataclass
class CbfQpConfig:
    """Parameters of the CBF-QP filter. Loadable from YAML with pydrake's yaml_load_typed."""

    # Discrete-time class-K rate: h may shrink by at most this fraction of itself per step.
    gamma: float = 0.2
    # epsilon: bound on each component of a normal's increment per step. The rows are first
    # order in dn and h is concave in n, so larger steps overstate the gain: 0.1 let a thin
    # ellipsoid's barrier fall ~4 mm below its linear prediction in one step; 0.05 kept 1000
    # random scenes collision-free within the 5 mm margin (tests/test_closed_loop_kinematic.py).
    normal_step_bound: float = 0.05
    # W: weight of rotation deviation relative to translation [m^2 / rad^2].
    rotation_weight: float = 0.01
    # rho: cost on normal increments, so the QP has a unique minimiser and stays well scaled
    # (1e-2: a full normal step of 0.1 per component costs as much as 1.7 cm of deviation).
    normal_regularization: float = 1e-2
    # kappa: reward for normal increments that raise h (a term -kappa grad_n h . dn). Without it
    # a normal only turns when its row is tight, so h(n) lags far behind the true separation and
    # the filter brakes needlessly. The reward never changes the action when the nominal is
    # safe: raising h only loosens the rows. 0 turns it off.
    normal_ascent_weight: float = 0.02
    # Required clearance between the hyperplane and each ellipsoid's surface (h - margin) [m]; it
    # absorbs the first-order error of the rows (h is concave in n) and the solver's tolerance.
    safety_margin: float = 0.005
    # End-effector ellipsoid: semi-axes in the end-effector frame E and its centre p_EC.
    ee_semi_axes: list[float] = field(default_factory=lambda: [0.05, 0.05, 0.07])
    p_EC: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Per-step scaling of the normalised action (LIBERO's OSC: 0.05 m, 0.5 rad).
    max_translation: float = 0.05
    max_rotation: float = 0.5
    # A solver name (osqp, clarabel, scs, mosek, gurobi) and options merged over our defaults.
    solver: str = "osqp"
    solver_options: dict[str, float] = field(default_factory=dict)
    # Solver tried once more when the first one fails (iteration limit, numerical trouble,
    # infeasibility); "" for none. Only if it fails too does the filter stop.
    fallback_solver: str = "clarabel"
    # A solution violating any row or bound by more than this is rejected (emergency stop).
    constraint_tolerance: float = 1e-6
    # Account for each obstacle's estimated velocity over one control step.
    use_obstacle_velocity: bool = True
    time_step: float = 0.05
    # If the nominal action already satisfies every row with dn = 0, it is the QP's unique
    # minimiser; return it without calling the solver.
    skip_solve_when_nominal_safe: bool = True
    # Obstacles smaller than this in any semi-axis are treated as corrupt input [m].
    min_semi_axis: float = 1e-4
    # Where an obstacle's virtual normal starts when the filter first sees it: "separating", the
    # normal of the best separating hyperplane (max of h over unit normals, a small SOCP, about
    # 0.1 ms once per obstacle; c_R - c_O where that gives a larger h, as for intersecting
    # ellipsoids), or "centre", along c_R - c_O. The centre direction can make
    # separated ellipsoids look intersecting: on SafeLIBERO object/1 and object/3 level I
    # (episodes 30..39) it started h below zero in 19 of 20 episodes where the best normal gives
    # h > 0 in 19, and the filter pushed the arm away for its first steps (benchmarks/RESULTS.md).
    initial_normal: str = "separating"

    def __post_init__(self):
        checks = {
            "gamma must lie in (0, 1]": 0.0 < self.gamma <= 1.0,
            "normal_step_bound must be positive": self.normal_step_bound > 0.0,
            "rotation_weight must be positive": self.rotation_weight > 0.0,
            "normal_regularization must be positive": self.normal_regularization > 0.0,
            "normal_ascent_weight must be non-negative": self.normal_ascent_weight >= 0.0,
            "safety_margin must be non-negative": self.safety_margin >= 0.0,
            "ee_semi_axes must be three positive numbers": len(self.ee_semi_axes) == 3
            and all(a > 0 for a in self.ee_semi_axes),
            "p_EC must have three entries": len(self.p_EC) == 3,
            "max_translation and max_rotation must be positive": self.max_translation > 0
            and self.max_rotation > 0,
            "time_step must be positive": self.time_step > 0,
            "initial_normal must be 'separating' or 'centre'": self.initial_normal
            in ("separating", "centre"),
        }
        for message, ok in checks.items():
            if not ok:
                raise ValueError(f"CbfQpConfig: {message}")

    @property
    def scaling(self) -> OscActionScaling:
        return OscActionScaling(self.max_translation, self.max_rotation)


@dataclass(frozen=True, eq=False)
class Obstacle:
    """An obstacle for the filter: a stable name (keys its virtual normal), its ellipsoid and its
    estimated world-frame velocity [m/s]."""

    name: str
    ellipsoid: Ellipsoid
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        if not isinstance(self.ellipsoid, Ellipsoid):
            raise ValueError(f"Obstacle {self.name!r}: ellipsoid must be an Ellipsoid")
        velocity = np.array(self.velocity, dtype=float)
        if velocity.shape != (3,):
            raise ValueError(f"Obstacle {self.name!r}: velocity must have shape (3,)")
        velocity.setflags(write=False)
        object.__setattr__(self, "velocity", velocity)
        # The filter's per-step view of this (immutable) obstacle, packed once:
        # centre, semi-axes, velocity, shape matrix.
        e = self.ellipsoid
        packed = np.concatenate([e.center, e.semi_axes, velocity, e.shape_matrix.reshape(-1)])
        packed.setflags(write=False)
        object.__setattr__(self, "packed", packed)


@dataclass(frozen=True)
class FilterStatus:
    """What the filter did in one step.

    Attributes:
        obstacle_names: the obstacles considered, in input order.
        barrier_values: h_j - safety_margin [m] at the current state, with the normals used for
            the rows (negative: that plane no longer certifies the clearance).
        active_obstacles: names whose row is tight at the solution.
        emergency_stop: whether the output is the emergency-stop action.
        reason: why it stopped ('' otherwise).
        solved: whether the solver was called (False when the nominal action was already safe).
        solver: the name of the solver that produced the action (the fallback's if it did).
        solve_time_s: wall time of the whole filter step.
        max_violation: largest row or bound violation of the returned solution.
        intervention: |safe - nominal| in physical units (metres and radians together).
    """

    obstacle_names: tuple[str, ...] = ()
    barrier_values: tuple[float, ...] = ()
    active_obstacles: tuple[str, ...] = ()
    emergency_stop: bool = False
    reason: str = ""
    solved: bool = False
    solver: str = ""
    solve_time_s: float = 0.0
    max_violation: float = 0.0
    intervention: float = 0.0

    @property
    def min_barrier(self) -> float:
        return min(self.barrier_values, default=float("inf"))


@dataclass(frozen=True)
class FilterResult:
    """The filtered action, the normals for the next step and what happened.

    `decision` is the QP's solution (dc [m], dtheta [rad], then dn_j for each obstacle in input
    order), or None after an emergency stop.
    """

    action: np.ndarray
    normals: Mapping[str, np.ndarray]
    status: FilterStatus
    decision: np.ndarray | None = None


class _InvalidInputError(Exception):
    pass


class _Program:
    """The QP's MathematicalProgram for a fixed number m of obstacles."""

    def __init__(
        self,
        num_obstacles: int,
        hessian_diagonal_head: np.ndarray,
        rho: float,
        action_bound: np.ndarray,
        normal_step_bound: float,
    ):
        m = num_obstacles
        self.num_vars = _ACTION_DOFS + 3 * m
        self.prog = MathematicalProgram()
        self.x = self.prog.NewContinuousVariables(self.num_vars, "x")
        diagonal = np.concatenate([hessian_diagonal_head, np.full(3 * m, 2.0 * rho)])
        self.hessian = np.diag(diagonal)
        self.cost = self.prog.AddQuadraticCost(
            self.hessian, np.zeros(self.num_vars), 0.0, self.x, is_convex=True
        )
        # One dense block of 2m rows over the whole decision vector (dense, so it stays an
        # updatable LinearConstraint): the m CBF rows, then m tangency rows n_j . dn_j = 0, the
        # first-order form of |n_j| = 1. Without those a radial dn_j would "raise" h (which is
        # homogeneous in n) in the linearisation, though renormalising undoes it.
        self.A = np.zeros((2 * m, self.num_vars))
        self.lower = np.zeros(2 * m)
        self.upper = np.concatenate([np.full(m, np.inf), np.zeros(m)])
        self.rows = self.prog.AddLinearConstraint(self.A, self.lower, self.upper, self.x)
        # The box is the same every step: the action limits, then epsilon for the normals.
        self.upper_bound = np.concatenate([action_bound, np.full(3 * m, normal_step_bound)])
        self.box = self.prog.AddBoundingBoxConstraint(-self.upper_bound, self.upper_bound, self.x)
        self.initial_guess = np.zeros(self.num_vars)
        self.linear_cost = np.zeros(self.num_vars)


def _first_normal(robot: Ellipsoid, obstacle: Obstacle) -> np.ndarray:
    try:
        return separating_normal(robot, obstacle.ellipsoid)
    except RuntimeError as error:
        logger.warning("obstacle %r: %s; its normal starts along c_R - c_O", obstacle.name, error)
        return initial_normal(robot, obstacle.ellipsoid)


class CbfQp:
    """The CBF-QP filter. Stateless between calls except for its reusable programs: the virtual
    normals are passed in and returned, so that a Drake system can keep them in its Context."""

    def __init__(
        self,
        config: CbfQpConfig | None = None,
        *,
        solver: str | SolverInterface | None = None,
        solver_options: Mapping[str, object] | SolverOptions | None = None,
    ):
        self.config = config or CbfQpConfig()
        self.solver, self.solver_options, self.solver_name = make_solver(
            solver if solver is not None else self.config.solver,
            solver_options if solver_options is not None else self.config.solver_options,
        )
        cfg = self.config
        self._fallback = None
        self._last_solver_name = self.solver_name
        if cfg.fallback_solver and cfg.fallback_solver.lower() != self.solver_name:
            self._fallback = make_solver(cfg.fallback_solver)
        self._ee_semi_axes = np.asarray(cfg.ee_semi_axes, dtype=float)
        self._p_EC = np.asarray(cfg.p_EC, dtype=float)
        self._hessian_head = np.array([2.0] * 3 + [2.0 * cfg.rotation_weight] * 3)
        self._action_bound = np.array([cfg.max_translation] * 3 + [cfg.max_rotation] * 3)
        # One program per number of obstacles, each built the first time that count is seen
        # and afterwards only updated: a changing obstacle count never rebuilds per step.
        self._programs: dict[int, _Program] = {}

    @property
    def program_sizes(self) -> tuple[int, ...]:
        """The obstacle counts for which a program has been built so far."""
        return tuple(sorted(self._programs))

    def end_effector_ellipsoid(self, p_WE, R_WE, ee_shape=None) -> Ellipsoid:
        """The end-effector ellipsoid in W: the configured one, or `ee_shape`'s."""
        semi_axes, p_EC = self._ee_shape(ee_shape)
        R_WE = np.asarray(R_WE, dtype=float)
        return Ellipsoid(
            center=np.asarray(p_WE, dtype=float) + R_WE @ p_EC, rotation=R_WE, semi_axes=semi_axes
        )

    @staticmethod
    def _robot_ellipsoid(c_R, R_WE, semi_axes, Q_R) -> Ellipsoid:
        try:
            return Ellipsoid(center=c_R, rotation=R_WE, semi_axes=semi_axes)
        except ValueError:  # R_WE passed the filter's rotation check (1e-4), not Ellipsoid's
            return Ellipsoid.from_shape_matrix(c_R, Q_R)

    def _ee_shape(self, ee_shape) -> tuple[np.ndarray, np.ndarray]:
        """(semi-axes along E's axes, p_EC): the configured shape, or a per-step one given as
        6 numbers [a_x, a_y, a_z, p_EC] (e.g. a taller ellipsoid while carrying)."""
        if ee_shape is None:
            return self._ee_semi_axes, self._p_EC
        shape = np.asarray(ee_shape, dtype=float).reshape(-1)
        if shape.shape != (6,) or not np.all(np.isfinite(shape)) or np.any(shape[:3] <= 0):
            raise _InvalidInputError(
                f"end-effector shape must be 3 positive semi-axes and p_EC, got {shape.tolist()}"
            )
        return shape[:3], shape[3:]

    def filter(
        self,
        nominal_action,
        p_WE,
        R_WE,
        obstacles: Sequence[Obstacle],
        normals: Mapping[str, np.ndarray] | None = None,
        ee_shape=None,
    ) -> FilterResult:
        """Returns the admissible action closest to `nominal_action`.

        Args:
            nominal_action: the policy's normalised 7-D action.
            p_WE, R_WE: the end-effector frame's position and orientation in W.
            obstacles: the obstacles to avoid (possibly none).
            normals: virtual normals from the previous step, by obstacle name; obstacles without
                one start as `config.initial_normal` says.
            ee_shape: this step's end-effector ellipsoid [a_x, a_y, a_z, p_EC] in E, if not the
                configured one (knows_drake.perception.end_effector_shape).
        """
        start = time.perf_counter()
        normals = dict(normals or {})
        try:
            return self._filter(nominal_action, p_WE, R_WE, obstacles, normals, start, ee_shape)
        except _InvalidInputError as error:
            return self._emergency_stop(nominal_action, normals, str(error), start)
        except Exception as error:  # the control loop must never see an exception
            logger.exception("CBF-QP filter failed unexpectedly")
            return self._emergency_stop(
                nominal_action, normals, f"internal error: {type(error).__name__}: {error}", start
            )

    # --- internals -------------------------------------------------------------------------

    def _emergency_stop(self, nominal_action, normals, reason, start, **status_fields):
        logger.warning("CBF-QP emergency stop: %s", reason)
        status = FilterStatus(
            emergency_stop=True,
            reason=reason,
            solver=self.solver_name,
            solve_time_s=time.perf_counter() - start,
            **status_fields,
        )
        return FilterResult(emergency_stop_action(nominal_action), normals, status)

    def _validated_inputs(self, nominal_action, p_WE, R_WE, obstacles):
        """Checks every input; returns the clipped nominal, the pose and stacked obstacle data."""
        nominal = np.asarray(nominal_action, dtype=float).reshape(-1)
        if nominal.shape != (ACTION_SIZE,):
            raise _InvalidInputError(f"nominal action has shape {nominal.shape}, expected (7,)")
        p_WE = np.asarray(p_WE, dtype=float).reshape(-1)
        R_WE = np.asarray(R_WE, dtype=float)
        if p_WE.shape != (3,) or R_WE.shape != (3, 3):
            raise _InvalidInputError("end-effector pose must be p_WE (3,) and R_WE (3, 3)")
        for index, obstacle in enumerate(obstacles):
            if not isinstance(obstacle, Obstacle):
                raise _InvalidInputError(
                    f"obstacle {index} is not an Obstacle (got {type(obstacle)})"
                )
        names = tuple(o.name for o in obstacles)
        if len(set(names)) != len(names):
            raise _InvalidInputError(f"duplicate obstacle names in {names}")
        m = len(obstacles)
        packed = np.array([o.packed for o in obstacles]).reshape(m, 18)
        problem, index = _kernels.input_problem(
            nominal, p_WE, R_WE, packed, self.config.min_semi_axis
        )
        if problem:
            raise _InvalidInputError(
                {
                    _kernels.NOMINAL_NOT_FINITE: "nominal action is not finite",
                    _kernels.POSE_NOT_FINITE: "end-effector pose is not finite",
                    _kernels.NOT_A_ROTATION: "end-effector orientation is not a rotation matrix",
                    _kernels.OBSTACLE_NOT_FINITE: f"obstacle {names[index]!r} is not finite",
                    _kernels.OBSTACLE_DEGENERATE: f"obstacle {names[index]!r} is degenerate "
                    f"(semi-axes {packed[index, 3:6]})",
                }[problem]
            )
        centers, velocities = packed[:, 0:3], packed[:, 6:9]
        shapes = packed[:, 9:18].reshape(m, 3, 3)
        # Normalised actions beyond [-1, 1] are clipped by the controller anyway.
        nominal = np.minimum(np.maximum(nominal, -1.0), 1.0)  # np.clip is slow on small arrays
        return nominal, p_WE, R_WE, names, centers, shapes, velocities

    def _filter(
        self, nominal_action, p_WE, R_WE, obstacles, normals, start, ee_shape=None
    ) -> FilterResult:
        cfg = self.config
        nominal, p_WE, R_WE, names, centers, shapes, velocities = self._validated_inputs(
            nominal_action, p_WE, R_WE, obstacles
        )
        ee_semi_axes, p_EC = self._ee_shape(ee_shape)
        x_nominal = nominal[:_ACTION_DOFS] * self._action_bound  # physical [m, rad] per step
        lever_arm = R_WE @ p_EC
        c_R = p_WE + lever_arm
        Q_R = (R_WE * ee_semi_axes**2) @ R_WE.T
        m = len(names)

        # Rows for every obstacle, from the remembered normals (a missing one starts as
        # cfg.initial_normal says; the kernel's own fallback is c_R - c_O);
        # `evaluate_barriers` is the numpy reference of this compiled kernel.
        remembered = np.array([normals.get(name, _NO_NORMAL) for name in names]).reshape(m, 3)
        if cfg.initial_normal == "separating":
            first_sight = ~(np.linalg.norm(remembered, axis=1) > 1e-9)  # also NaN rows
            if first_sight.any():
                robot = self._robot_ellipsoid(c_R, R_WE, ee_semi_axes, Q_R)
                for j in np.flatnonzero(first_sight):
                    remembered[j] = _first_normal(robot, obstacles[j])
        n, grad_normal = np.empty((m, 3)), np.empty((m, 3))
        h, lower, row_action = np.empty(m), np.empty(m), np.empty((m, _ACTION_DOFS))
        finite = _kernels.cbf_rows(
            c_R,
            Q_R,
            lever_arm,
            centers,
            shapes,
            velocities,
            remembered,
            cfg.gamma,
            cfg.safety_margin,
            cfg.time_step,
            cfg.use_obstacle_velocity,
            n,
            h,
            row_action,
            grad_normal,
            lower,
        )
        if not finite:
            raise _InvalidInputError("non-finite CBF coefficients (check obstacle and pose inputs)")

        h_values = tuple(h.tolist())
        if cfg.skip_solve_when_nominal_safe and _kernels.nominal_is_safe(
            row_action, x_nominal, lower
        ):
            # The QP's minimiser is then separable: the nominal action, and for each normal the
            # maximiser of kappa grad_n h . dn - rho |dn|^2 on its tangent plane (here scaled
            # into the box rather than solved exactly when the box binds).
            gain = cfg.normal_ascent_weight / (2.0 * cfg.normal_regularization)
            increments = _kernels.tangent_ascent_steps(n, grad_normal, gain, cfg.normal_step_bound)
            new_normals = dict(normals)
            new_normals.update(zip(names, _kernels.renormalised(n, increments), strict=True))
            status = FilterStatus(
                obstacle_names=names,
                barrier_values=h_values,
                solver=self.solver_name,
                solve_time_s=time.perf_counter() - start,
            )
            action = nominal  # exactly the (clipped) nominal, not a rescaled copy
            decision = np.concatenate([x_nominal, increments.reshape(-1)])
            return FilterResult(action, new_normals, status, decision)

        status_fields = dict(obstacle_names=names, barrier_values=h_values, solved=True)
        x, row_slack, max_violation, failure = self._solve(
            x_nominal, row_action, n, grad_normal, lower
        )
        if failure:
            return self._emergency_stop(
                nominal, normals, failure, start, max_violation=max_violation, **status_fields
            )

        new_normals = dict(normals)
        moved = _kernels.renormalised(n, x[_ACTION_DOFS:].reshape(m, 3))
        new_normals.update(zip(names, moved, strict=True))
        status = FilterStatus(
            **status_fields,
            active_obstacles=tuple(
                name for name, s in zip(names, row_slack, strict=True) if s < 1e-6
            ),
            solver=self._last_solver_name,
            solve_time_s=time.perf_counter() - start,
            max_violation=max_violation,
            intervention=math.dist(x[:_ACTION_DOFS], x_nominal),
        )
        action = nominal.copy()  # keeps the gripper command
        action[:_ACTION_DOFS] = x[:_ACTION_DOFS] / self._action_bound
        return FilterResult(action, new_normals, status, x)

    def _program_for(self, num_obstacles: int) -> _Program:
        program = self._programs.get(num_obstacles)
        if program is None:
            program = _Program(
                num_obstacles,
                self._hessian_head,
                self.config.normal_regularization,
                self._action_bound,
                self.config.normal_step_bound,
            )
            self._programs[num_obstacles] = program
        return program

    def _solve(self, x_nominal, row_action, n, grad_normal, lower):
        """Updates the program's coefficients and solves.

        Returns (x, row slack, max violation, failure reason or '').
        """
        cfg = self.config
        m = len(lower)
        program = self._program_for(m)

        A = program.A
        _kernels.fill_program(
            A,
            program.linear_cost,
            program.lower,
            row_action,
            grad_normal,
            n,
            lower,
            x_nominal,
            self._hessian_head,
            cfg.normal_ascent_weight,
        )
        program.cost.evaluator().UpdateCoefficients(
            program.hessian, program.linear_cost, 0.0, is_convex=True
        )
        program.rows.evaluator().UpdateCoefficients(A, program.lower, program.upper)
        upper = program.upper_bound
        program.initial_guess[:_ACTION_DOFS] = x_nominal
        attempts = [(self.solver, self.solver_options, self.solver_name)]
        if self._fallback is not None:
            attempts.append(self._fallback)
        failures = []
        for solver, options, name in attempts:
            result = solver.Solve(program.prog, program.initial_guess, options)
            if not result.is_success():
                failures.append(f"{result.get_solution_result().name} ({name})")
                continue
            x = result.get_x_val()  # program.x is the program's whole decision vector, in order
            if not np.isfinite(x.sum()):
                failures.append(f"non-finite solution ({name})")
                continue
            row_slack, max_violation = _kernels.check_solution(A, x, lower, upper, m)
            if max_violation > cfg.constraint_tolerance:
                failures.append(
                    f"solution violates its constraints by {max_violation:.2e} ({name})"
                )
                continue
            if failures:
                logger.info(
                    "CBF-QP: %s failed (%s); %s solved it", self.solver_name, failures[0], name
                )
            self._last_solver_name = name
            return x, row_slack, max_violation, ""  # check_solution clipped x into the box
        return None, None, 0.0, "QP " + "; ".join(failures)
