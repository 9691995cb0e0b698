"""The CBF-QP safety filter (KNOWS appendix A), framework-free, with an exact certificate.

For each obstacle j the barrier is the separating-hyperplane value

    h_j(n) = n . (c_R - c_O) - sqrt(n' Q_R n) - sqrt(n' Q_O n),    |n| = 1,

whose maximum over n is the signed distance between the end-effector ellipsoid R and obstacle j
(the translational penetration depth when negative). Any unit n gives a lower bound of it, so
h_j(n) > 0 for some n proves the two disjoint. Each control step:

1. Refines every obstacle's normal to the best separating one at the current pose (Newton's
   method on the sphere, warm-started from the carried normal; compiled), giving H_j = h_j -
   margin, exact to the ascent's convergence and a lower bound whatever it reaches.
2. Certifies a candidate step (dc, dtheta) exactly: at the predicted next pose (p + dc,
   exp(dtheta) R) against each obstacle's predicted position (c_O + v dt), an ascent from the
   current normal must reach h_next - margin >= (1 - gamma) H_j, or >= H_j where H_j < 0 (inside
   the margin: the overlap may not deepen). For static obstacles zero motion always passes.
   With `recovery_step` d > 0, a step inside the margin must instead reach H_j + min(d, -H_j):
   if the barrier realised a step later falls short of the prediction by at most d (the
   controller's lag, the estimate's drift), the realised H then stays >= -d, where the nominal
   condition would let such shortfalls add up step after step.
3. Returns the nominal action if it is certified; otherwise solves

       min |dc - dc_nom|^2 + W |dtheta - dtheta_nom|^2
       s.t. n_j . dc + grad_theta h_j . dtheta >= -gamma max(H_j, 0) + n_j . v_j dt,

   with the step's rotation s dtheta_nom + e, s in [0, 1], |e|_inf <= `max_added_rotation` (a
   trust region: the rotation rows are first order, and for the long, offset gripper they
   overstate the gain several times), and certifies its solution.
4. If that fails, holds the rotation (the QP's, the policy's, then none) and re-solves for the
   translation alone with each normal refined at the rotated pose and then fixed. With rotation
   and normals fixed, h_next is linear in dc, so these rows are exact, not linearised: a
   solution satisfies the certificate by construction (and is checked like any other). This
   three-variable projection is solved exactly by a compiled dual active-set method.
   Where no step recovers d from every pair inside the margin, the re-solve is repeated with
   the nominal condition (certificate "no_recovery").
5. Only when none of these is certified does it stop (zero motion): with static obstacles that
   cannot happen, with moving ones it means no step within the action box keeps clear.

Why this design: certifying a step and repairing it cost tens of microseconds per obstacle,
while the linearised rows alone (the earlier formulation, with a free normal increment per
obstacle in the QP) were unsound for flat and elongated shapes, h being concave in n. Repairing
by re-solving with exact rows keeps more of the policy's motion than backtracking towards zero
would. The normals are no longer QP variables: at its maximiser a normal's first-order gain is
zero. The full-step QP has seven variables (dc, dtheta, s); rows that cannot bind anywhere in the
action box are dropped. It is solved first by a compiled dual active-set method (Goldfarb and
Idnani's; exact, tens of microseconds for these few variables, where OSQP through Drake took
half a millisecond at 80 rows); the configured solver, through the MathematicalProgram, decides
where that fails, or every step with `compiled_qp` False. Above `interior_point_above_rows`
rows the interior-point solver is tried before the configured one.

Robot bodies (`CbfQpConfig.robot_body`): "end_effector" is the one ellipsoid above; "gripper"
and "arm" are several parts (knows_drake.values.RobotPart, given each step), each with its own
barrier and normal per obstacle, all rows over the same step (dc, dtheta). A part rigidly attached
to E moves exactly with E; a part that moves through the arm's joints (an arm link) moves by its
motion Jacobian, J_PE (dc, dtheta), which the certificate follows as the model of its motion
(the links' ellipsoids carry a margin for that model's error). R above is then each part in turn.

The plant (`CbfQpConfig.plant`): "kinematic" takes E's motion over the step to be the commanded
delta, as the paper does. "osc" takes it to be LIBERO's OSC's response, alpha d + beta v with v
E's velocity now (knows_drake.cbf.osc_response; alpha is about 0.13): every step above is then
that motion, the action box becomes the motions the box's commands make, and a certified motion
is returned as the command that makes it; the filter then adds no rotation (the model's error
grows with it). Standing still is then a motion the command may not reach (E coasts), so "zero
motion passes" holds only where the drift is within the box.

One MathematicalProgram is built per (variables, rows) size, the first time that size is seen;
after that only its coefficients change from step to step. Anything that goes wrong (non-finite or
implausible input, degenerate ellipsoid, a failed solve, no certified step) yields an emergency
stop with the reason in the status, never an exception. Corrupt carried normals are dropped.
"""

# No `from __future__ import annotations` here: pydrake's YAML loader reads the dataclass
# field types, which must stay real types rather than strings.
import contextlib
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.solvers import (
    MathematicalProgram,
    SolutionResult,
    SolverInterface,
    SolverOptions,
)

from knows_drake.cbf import _kernels
from knows_drake.cbf.actions import (
    ACTION_SIZE,
    OscActionScaling,
    added_rotation,
    emergency_stop_action,
)
from knows_drake.cbf.barrier import max_barrier
from knows_drake.cbf.osc_response import OscResponse
from knows_drake.cbf.solvers import make_solver
from knows_drake.geometry import Ellipsoid
from knows_drake.values import ROBOT_BODIES, RobotBody, RobotPart

logger = logging.getLogger(__name__)

PLANTS = ("kinematic", "osc")  # CbfQpConfig.plant
_MAX_SPEED = 10.0  # [m/s, rad/s]: an end-effector velocity beyond this is corrupt input
_TRANSLATION = slice(0, 3)
_ROTATION = slice(3, 6)
_ACTION_DOFS = 6
_NO_NORMAL = np.full(3, np.nan)
_ZERO3 = np.zeros(3)
_EYE3 = np.eye(3)
_NO_ROTATION = np.zeros(0)


@dataclass
class CbfQpConfig:
    """Parameters of the CBF-QP filter. Loadable from YAML with pydrake's yaml_load_typed."""

    # Discrete-time class-K rate: h may shrink by at most this fraction of itself per step.
    gamma: float = 0.2
    # epsilon, rho and kappa belonged to the linearised virtual-normal increments; the normals are
    # now refined exactly each step (see the module docstring). Kept so that older YAML loads.
    normal_step_bound: float = 0.05
    normal_regularization: float = 1e-2
    normal_ascent_weight: float = 0.02
    # W: weight of rotation deviation relative to translation [m^2 / rad^2].
    rotation_weight: float = 0.01
    # Rotation the filter may add per step beyond what the policy asked for [rad per axis]: the
    # step's rotation is s dtheta_nom + e with s in [0, 1] (braking the policy's own rotation is
    # free to choose) and |e|_inf <= this. The rotation rows are first order (for the LIBERO
    # gripper they overstate the gain ~3x), so this trust region keeps the QP's proposals where
    # its rows hold. 0 forbids added rotation.
    max_added_rotation: float = 0.1
    # Newton iterations of each normal's ascent per certificate (a few suffice when warm).
    normal_iterations: int = 30
    # Required clearance between the hyperplane and each ellipsoid's surface (h - margin) [m]: the
    # certificate keeps the ellipsoids this far apart (the controller's tracking error, not the
    # rows' linearisation, is what it must absorb now).
    safety_margin: float = 0.005
    # How far the barrier realised one step later may fall short of the certified prediction [m]
    # (the controller lagging its command, the obstacle estimate drifting). Inside the margin a
    # certified step must then recover this much (up to the margin's edge), so that shortfalls up
    # to it cannot add up: the realised H stays >= -recovery_step. Where no step recovers, one
    # that does not deepen is taken (certificate "no_recovery"). 0: the prediction is trusted,
    # and inside the margin a step need only not deepen.
    recovery_step: float = 0.0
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
    # Above this many binding rows the fallback solver (an interior-point method, whose
    # iteration count barely grows with the rows) is tried first: ADMM (OSQP) needed thousands
    # of iterations, up to its limit, on some 50-obstacle steps. -1: always the configured order.
    interior_point_above_rows: int = 8
    # Solve each QP first with the compiled dual active-set method (exact for these few
    # variables, tens of microseconds), the solver above deciding only where it fails. False:
    # the solver above every step, through the MathematicalProgram.
    compiled_qp: bool = True
    # A QP solution violating any row or bound by more than this is rejected (then the held-
    # rotation re-solves are tried, then the emergency stop).
    constraint_tolerance: float = 1e-6
    # Account for each obstacle's estimated velocity over one control step.
    use_obstacle_velocity: bool = True
    time_step: float = 0.05
    # If the nominal action passes the exact certificate, return it without calling the solver
    # (False: always solve the QP, as an ablation).
    skip_solve_when_nominal_safe: bool = True
    # Obstacles smaller than this in any semi-axis are treated as corrupt input [m].
    min_semi_axis: float = 1e-4
    # Where an obstacle's normal's ascent starts when the filter first sees it: "separating", the
    # best of c_R - c_O and the axis directions, with the best separating hyperplane's SOCP
    # (about 0.1 ms) as a backstop where those find no separating plane; or "centre", c_R - c_O
    # alone. Either is then refined to the maximiser each step, so the choice only matters where
    # h has several local maxima (overlapping ellipsoids).
    initial_normal: str = "separating"
    # The robot body the filter protects: "end_effector" (the ellipsoid above, the paper's),
    # "gripper" (hand and fingers) or "arm" (gripper and arm links). The latter two come as parts
    # with each step (`filter(..., robot_parts=...)`), from the robot's state.
    robot_body: str = "end_effector"
    # The plant model the certificate predicts a step with: "kinematic", E moves by the
    # commanded delta within the step (the paper's); "osc", by LIBERO's OSC's response to it
    # (knows_drake.cbf.osc_response: about 13 % of the delta within its own step, plus the motion
    # E carries in, so `filter(..., end_effector_velocity=...)` is then needed), with the OSC's
    # stiffness [1/s^2] and damping ratio. The "osc" plant adds no rotation (max_added_rotation
    # is not used): its model's error grows with the commanded rotation.
    plant: str = "kinematic"
    osc_stiffness: float = 150.0
    osc_damping_ratio: float = 1.0

    def __post_init__(self):
        recovery_ok = 0.0 <= self.recovery_step < self.max_translation
        checks = {
            "gamma must lie in (0, 1]": 0.0 < self.gamma <= 1.0,
            "normal_step_bound must be positive": self.normal_step_bound > 0.0,
            "rotation_weight must be positive": self.rotation_weight > 0.0,
            "normal_regularization must be positive": self.normal_regularization > 0.0,
            "normal_ascent_weight must be non-negative": self.normal_ascent_weight >= 0.0,
            "max_added_rotation must be non-negative": self.max_added_rotation >= 0.0,
            "normal_iterations must be positive": self.normal_iterations > 0,
            "safety_margin must be non-negative": self.safety_margin >= 0.0,
            "recovery_step must lie in [0, max_translation)": recovery_ok,
            "ee_semi_axes must be three positive numbers": len(self.ee_semi_axes) == 3
            and all(a > 0 for a in self.ee_semi_axes),
            "p_EC must have three entries": len(self.p_EC) == 3,
            "max_translation and max_rotation must be positive": self.max_translation > 0
            and self.max_rotation > 0,
            "time_step must be positive": self.time_step > 0,
            "initial_normal must be 'separating' or 'centre'": self.initial_normal
            in ("separating", "centre"),
            f"robot_body must be one of {ROBOT_BODIES}": self.robot_body in ROBOT_BODIES,
            f"plant must be one of {PLANTS}": self.plant in PLANTS,
            "osc_stiffness must be positive and osc_damping_ratio non-negative": (
                self.osc_stiffness > 0 and self.osc_damping_ratio >= 0
            ),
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


@dataclass(frozen=True, eq=False)
class SeparatingPlanes:
    """One filter step's hyperplanes, one per (part, obstacle) pair, parts outer and obstacles in
    input order (as FilterResult.decision orders them): each pair's unit normal n, pointing from
    the obstacle towards the part, is the one that step's row and barrier value use (the normal
    the filter carried from the previous step, refined at the current pose), and the ellipsoids'
    centres and shape matrices locate the plane along it. Held as the filter computed them
    (nothing is copied per step); `point` derives a plane's position when asked."""

    normals: np.ndarray  # (P * m, 3)
    part_centers: np.ndarray  # (P, 3)
    part_shapes: np.ndarray  # (P, 3, 3)
    obstacle_centers: np.ndarray  # (m, 3)
    obstacle_shapes: np.ndarray  # (m, 3, 3)

    def point(self, k: int) -> np.ndarray:
        """A point of pair k's hyperplane: halfway between the two ellipsoids' tangent planes
        along n (the midpoint of their support points), which lie h(n) apart."""
        m = len(self.obstacle_centers)
        n = self.normals[k]
        Q_R, Q_O = self.part_shapes[k // m], self.obstacle_shapes[k % m]
        support_R = self.part_centers[k // m] - Q_R @ n / math.sqrt(n @ Q_R @ n)
        support_O = self.obstacle_centers[k % m] + Q_O @ n / math.sqrt(n @ Q_O @ n)
        return 0.5 * (support_R + support_O)


@dataclass(frozen=True)
class FilterStatus:
    """What the filter did in one step.

    Attributes:
        obstacle_names: the obstacles considered, in input order.
        barrier_values: H_j = h_j - safety_margin [m] at the current state, with each normal at
            its best separating direction (negative: closer than the margin, or overlapping);
            with several parts, a lower bound once h_j exceeds FAR_APART.
        active_obstacles: names whose row is tight at the solution.
        emergency_stop: whether the output is the emergency-stop action.
        reason: why it stopped ('' otherwise).
        solved: whether a QP was solved (False when the nominal action was certified as is).
        solver: the name of the solver that produced the action (the fallback's if it did).
        solve_time_s: wall time of the whole filter step.
        max_violation: largest row or bound violation of the returned QP solution.
        intervention: |safe - nominal| in physical units (metres and radians together).
        certificate: how the returned step was certified: "nominal" (the policy's own action),
            "qp", "held_rotation" (translation re-solved with the rotation held and the
            normals fixed; with arm links, possibly that translation shortened and without
            rotation), "no_recovery" (as held_rotation, or standing still, under the nominal
            condition where no step recovers `recovery_step`), or "" (none: an emergency stop
            or no obstacles).
        predicted_barrier_values: h_j - safety_margin [m] at the predicted next pose and obstacle
            positions, certified lower bounds (empty after an emergency stop).
        added_rotation: rotation in the returned step that the policy did not ask for [rad]:
            |dtheta - s dtheta_nom| with s in [0, 1] the best scaling of the policy's rotation
            (so braking the policy's own rotation adds none).
        certificate_time_s: wall time spent refining normals and certifying steps.
        solver_failures: failures in this step that a later attempt made up for: a solver's
            (e.g. an iteration limit before the fallback solved it), or why the full-step QP's
            solution was not taken when the rotation was then held.
        part_names: the robot body's parts ("end_effector" for the one ellipsoid).
        barrier_parts: for each obstacle, the part closest to it (barrier_values and
            predicted_barrier_values are each obstacle's smallest over the parts).
        active_parts: the part of each active row, aligned with active_obstacles (an obstacle
            appears once per part whose row is tight).
        planes: the hyperplane of each (part, obstacle) pair that this step's rows and barrier
            values use (SeparatingPlanes; `plane` reads one); None where the step had none
            (no obstacles, or an emergency stop on invalid input). Not compared in ==.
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
    certificate: str = ""
    predicted_barrier_values: tuple[float, ...] = ()
    added_rotation: float = 0.0
    certificate_time_s: float = 0.0
    solver_failures: tuple[str, ...] = ()
    part_names: tuple[str, ...] = ()
    barrier_parts: tuple[str, ...] = ()
    active_parts: tuple[str, ...] = ()
    planes: SeparatingPlanes | None = field(default=None, compare=False)

    @property
    def min_barrier(self) -> float:
        return min(self.barrier_values, default=float("inf"))

    def plane(self, obstacle: str, part: str | None = None):
        """(n, point) of the hyperplane {x : n . x = n . point} between `part` (default: the part
        nearest `obstacle`, its barrier_parts entry) and `obstacle` this step, as (3,) arrays
        (SeparatingPlanes.normals and .point); None where this status has none."""
        if self.planes is None or obstacle not in self.obstacle_names:
            return None
        j = self.obstacle_names.index(obstacle)
        if part is None:
            part = self.barrier_parts[j] if self.barrier_parts else None
        if part not in self.part_names:
            return None
        k = self.part_names.index(part) * len(self.obstacle_names) + j
        return self.planes.normals[k].copy(), self.planes.point(k)

    def plane_offset(self, obstacle: str, part: str | None = None) -> float | None:
        """d of the hyperplane n . x = d of `plane(obstacle, part)`."""
        plane = self.plane(obstacle, part)
        return None if plane is None else float(plane[0] @ plane[1])

    @property
    def min_predicted_barrier(self) -> float:
        return min(self.predicted_barrier_values, default=float("inf"))


@dataclass(frozen=True)
class FilterResult:
    """The filtered action, the normals for the next step and what happened.

    `decision` is the certified step (dc [m], dtheta [rad]) followed, for each (part, obstacle)
    pair (parts outer, obstacles in input order), by the change from the normal used for its row
    to the one handed back (the latter is refined at the predicted next pose); None after an
    emergency stop. With several parts, `normals` is keyed "part|obstacle".
    """

    action: np.ndarray
    normals: Mapping[str, np.ndarray]
    status: FilterStatus
    decision: np.ndarray | None = None


class _InvalidInputError(Exception):
    pass


class _Program:
    """A QP over `num_vars` action variables with `num_rows` rows, built once and updated.

    With `trust_region`, the last variable is a scale s in [0, 1] of the policy's rotation and
    three more rows keep dtheta - s dtheta_nominal within +-max_added_rotation.
    """

    def __init__(self, num_vars: int, num_rows: int, trust_region: bool):
        total = num_vars + int(trust_region)
        self.prog = MathematicalProgram()
        self.x = self.prog.NewContinuousVariables(total, "x")
        self.cost = self.prog.AddQuadraticCost(
            np.eye(total), np.zeros(total), 0.0, self.x, is_convex=True
        )
        # Dense blocks over the whole decision vector (dense, so they stay updatable
        # LinearConstraints).
        self.A = np.zeros((num_rows, total))
        self.upper = np.full(num_rows, np.inf)
        self.rows = self.prog.AddLinearConstraint(self.A, np.zeros(num_rows), self.upper, self.x)
        self.trust = None
        if trust_region:
            self.trust_A = np.zeros((3, total))
            self.trust = self.prog.AddLinearConstraint(
                self.trust_A, -np.ones(3), np.ones(3), self.x
            )
        self.box = self.prog.AddBoundingBoxConstraint(-np.ones(total), np.ones(total), self.x)


def _sanitised_normals(normals) -> dict[str, np.ndarray]:
    """The carried normals that are usable, as unit vectors; corrupt ones (wrong shape, not
    finite, zero) are dropped with a warning so that their obstacles start afresh."""
    if not normals:
        return {}
    names = list(normals)
    try:  # one conversion when every entry is a 3-vector (the usual case)
        stacked = np.array(list(normals.values()), dtype=float).reshape(len(names), 3)
    except (TypeError, ValueError):
        stacked = np.full((len(names), 3), np.nan)
        for k, name in enumerate(names):
            with contextlib.suppress(TypeError, ValueError):  # wrong shape or type: stays NaN
                stacked[k] = normals[name]
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        norms = np.sqrt(np.einsum("ij,ij->i", stacked, stacked))
    if np.all((norms > 1e-150) & (norms < 1e150)):  # the usual case: no square over/underflowed
        return dict(zip(names, stacked / norms[:, np.newaxis], strict=True))
    with np.errstate(invalid="ignore", over="ignore"):
        scale = np.abs(stacked).max(axis=1)
        usable = (scale > 0.0) & (scale < np.inf)
        # Scaled first, so that no square overflows or underflows.
        scaled = stacked[usable] / scale[usable, np.newaxis]
    unit = scaled / np.sqrt(np.einsum("ij,ij->i", scaled, scaled))[:, np.newaxis]
    for k in np.flatnonzero(~usable):
        logger.warning("CBF-QP: dropping the corrupt carried normal of %r", names[k])
    return dict(zip((n for n, ok in zip(names, usable, strict=True) if ok), unit, strict=True))


def _rotation_matrix(rotation_vector) -> np.ndarray:
    """exp([w]x), the same rotation the kinematic model applies (knows_drake.kinematic)."""
    angle = math.sqrt(float(rotation_vector @ rotation_vector))
    if angle < 1e-12:
        return np.eye(3)
    k = rotation_vector / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


# Inputs beyond this magnitude [m, m/s] are corrupt (a workcell is metres across); it keeps every
# square in the arithmetic far from overflow.
_MAX_MAGNITUDE = 1e4
# Infeasibility, which OSQP and Clarabel report only with a certificate: final for that QP.
_INFEASIBLE = (SolutionResult.kInfeasibleConstraints, SolutionResult.kDualInfeasible)
# Cost weight pulling the rotation scale s of the full-step QP towards 1 (keeps it unique).
_SCALE_WEIGHT = 1e-6
# Rows are tightened by this much [m] so that a solver's residual cannot fail the certificate.
_ROW_TIGHTENING = 1e-6


END_EFFECTOR_PART = "end_effector"
# [m] With several parts, a pair's normal is refined only until h reaches this: beyond it the
# pair's barrier value is a lower bound of the distance, which is all the rows and the certificate
# need (at worst that pair's row is more cautious than it had to be).
FAR_APART = 0.15


def normal_key(part: str, obstacle: str) -> str:
    """The key of a (part, obstacle) pair's normal with several parts."""
    return f"{part}|{obstacle}"


class _Body:
    """The robot body of one step, stacked: P parts with centres c (P, 3), rotations R, semi-axes
    a, shape matrices Q; `rigid` parts with their pose in E (p_EC, R_EC), the others with their
    motion Jacobians J (P, 6, 6)."""

    def __init__(self, names, c, R, a, rigid, p_EC, R_EC, J, keyed):
        self.names, self.c, self.R, self.a = names, c, R, a
        self.Q = (R * (a * a)[:, np.newaxis, :]) @ R.transpose(0, 2, 1)
        self.rigid, self.p_EC, self.R_EC = rigid, p_EC, R_EC
        self.J = np.zeros((len(names), 6, 6)) if J is None else J
        self.keyed = keyed  # normals keyed by "part|obstacle" (else by obstacle)
        self.all_rigid = bool(rigid.all())
        # Each part's centre motion per dc with the rotation held: I for a rigid part.
        self.translation_maps = np.where(
            rigid[:, np.newaxis, np.newaxis], np.eye(3), self.J[:, :3, :3]
        )

    @classmethod
    def end_effector(cls, p_WE, R_WE, semi_axes, p_EC) -> "_Body":
        c = (p_WE + R_WE @ p_EC)[np.newaxis]
        return cls(
            (END_EFFECTOR_PART,), c, R_WE[np.newaxis], np.asarray(semi_axes)[np.newaxis],
            np.ones(1, dtype=bool), np.asarray(p_EC)[np.newaxis], np.eye(3)[np.newaxis],
            None, keyed=False,
        )  # fmt: skip

    @classmethod
    def from_parts(cls, parts, p_WE, R_WE) -> "_Body":
        if isinstance(parts, RobotBody):
            if parts.invalid_reason:
                raise _InvalidInputError(parts.invalid_reason)
            parts = parts.parts
        parts = tuple(parts)
        if not parts:
            raise _InvalidInputError("the robot body has no parts")
        for index, part in enumerate(parts):
            if not isinstance(part, RobotPart):
                raise _InvalidInputError(f"robot part {index} is not a RobotPart")
        names = tuple(part.name for part in parts)
        if len(set(names)) != len(names) or any("|" in name for name in names):
            raise _InvalidInputError(f"robot part names must be distinct, without '|': {names}")
        J = np.array([part.J_PE for part in parts])
        if not np.isfinite(J).all() or np.abs(J).max() > _MAX_MAGNITUDE:
            raise _InvalidInputError("a robot part's motion Jacobian is not finite")
        c = np.array([part.ellipsoid.center for part in parts])
        if np.abs(c - p_WE).max() > _MAX_MAGNITUDE:
            raise _InvalidInputError("a robot part is implausibly far")
        rigid = np.array([part.p_EC is not None for part in parts])
        p_EC = np.array([_ZERO3 if part.p_EC is None else part.p_EC for part in parts])
        R_EC = np.array([_EYE3 if part.R_EC is None else part.R_EC for part in parts])
        # A rigid part's pose now is where E puts it (its pose in E is what moves with E).
        R = np.array([part.ellipsoid.rotation for part in parts])
        R[rigid] = R_WE @ R_EC[rigid]
        c[rigid] = p_WE + p_EC[rigid] @ R_WE.T
        a = np.array([part.ellipsoid.semi_axes for part in parts])
        return cls(names, c, R, a, rigid, p_EC, R_EC, J, keyed=True)

    def key(self, p: int, obstacle: str) -> str:
        return normal_key(self.names[p], obstacle) if self.keyed else obstacle

    def moved(self, step, p_WE, R_WE):
        """(c, Q) of every part after the step (dc, dtheta): rigid parts exactly with E, the
        others by their motion Jacobians."""
        c, Q = np.empty_like(self.c), np.empty_like(self.Q)
        _kernels.moved_parts(
            step, _ZERO3, False, p_WE, R_WE, self.c, self.R, self.a, self.rigid, self.p_EC,
            self.R_EC, self.J, c, Q,
        )  # fmt: skip
        return c, Q

    def held_rotation(self, rotation, dc_guess, p_WE, R_WE):
        """(c, Q) of every part for the step (0, rotation), except that a non-rigid part's
        rotation is taken at (dc_guess, rotation) (it also follows dc), and for each part the
        3 x 3 map from dc to its centre's motion."""
        c, Q = np.empty_like(self.c), np.empty_like(self.Q)
        step = np.concatenate([_ZERO3, rotation])
        _kernels.moved_parts(
            step, dc_guess, True, p_WE, R_WE, self.c, self.R, self.a, self.rigid, self.p_EC,
            self.R_EC, self.J, c, Q,
        )  # fmt: skip
        return c, Q, self.translation_maps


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
        # The plant's one-step response: motion = alpha * commanded delta + beta * velocity.
        self._plant_gains = (1.0, 0.0)
        if cfg.plant == "osc":
            self._plant_gains = OscResponse(
                cfg.osc_stiffness, cfg.osc_damping_ratio, cfg.time_step
            ).gains()
        # The rotation the filter may add. The OSC plant adds none: what its model misses grows
        # with the commanded rotation (E's site swings as it turns, and rotation is realised at
        # about 0.08 of the command, not alpha), so gains credited to added rotation are not
        # realised.
        self._added_rotation_bound = 0.0 if cfg.plant == "osc" else cfg.max_added_rotation
        # One program per (variables, rows), each built the first time that size is seen and
        # afterwards only updated: a changing obstacle count never rebuilds per step.
        self._programs: dict[tuple[int, int], _Program] = {}
        self._identity2 = {k: 2.0 * np.eye(k) for k in (3, 6)}
        self._identity2_trust = np.diag([2.0] * 6 + [_SCALE_WEIGHT])
        self._box_rows = np.vstack([np.eye(3), -np.eye(3)])  # dc_lo <= dc <= dc_hi
        self._step_solver_failures: list[str] = []
        self._keys: dict[tuple, list[str]] = {}

    @property
    def program_sizes(self) -> tuple[int, ...]:
        """The row counts for which a full-step program has been built so far."""
        return tuple(sorted(rows for variables, rows in self._programs if variables == 6))

    def end_effector_ellipsoid(self, p_WE, R_WE, ee_shape=None) -> Ellipsoid:
        """The end-effector ellipsoid in W: the configured one, or `ee_shape`'s."""
        semi_axes, p_EC = self._ee_shape(ee_shape)
        R_WE = np.asarray(R_WE, dtype=float)
        return Ellipsoid(
            center=np.asarray(p_WE, dtype=float) + R_WE @ p_EC,
            rotation=R_WE,
            semi_axes=semi_axes,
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
        if (
            shape.shape != (6,)
            or not np.all(np.isfinite(shape))
            or np.any(shape[:3] <= 0)
            or np.any(np.abs(shape) > _MAX_MAGNITUDE)
        ):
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
        robot_parts=None,
        end_effector_velocity=None,
    ) -> FilterResult:
        """Returns the certified action closest to `nominal_action`.

        Args:
            nominal_action: the policy's normalised 7-D action.
            p_WE, R_WE: the end-effector frame's position and orientation in W.
            obstacles: the obstacles to avoid (possibly none).
            normals: normals from the previous step, by obstacle name (warm starts; corrupt
                ones are dropped); obstacles without one start as `config.initial_normal` says.
            ee_shape: this step's end-effector ellipsoid [a_x, a_y, a_z, p_EC] in E, if not the
                configured one (knows_drake.perception.end_effector_shape).
            robot_parts: the robot body as parts (a sequence of knows_drake.values.RobotPart,
                or a RobotBody), which `config.robot_body` "gripper" and "arm" need; a
                RobotBody without parts (its inputs were unusable) stops with its reason.
            end_effector_velocity: E's spatial velocity [v_WE; w_WE] now (m/s, rad/s), which
                `config.plant` "osc" needs (the motion E carries into the step).
        """
        start = time.perf_counter()
        normals = _sanitised_normals(normals)
        try:
            return self._filter(
                nominal_action,
                p_WE,
                R_WE,
                obstacles,
                normals,
                start,
                ee_shape,
                robot_parts,
                end_effector_velocity,
            )
        except _InvalidInputError as error:
            return self._emergency_stop(nominal_action, normals, str(error), start)
        except Exception as error:  # the control loop must never see an exception
            logger.exception("CBF-QP filter failed unexpectedly")
            return self._emergency_stop(
                nominal_action,
                normals,
                f"internal error: {type(error).__name__}: {error}",
                start,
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
        if np.abs(p_WE).max() > _MAX_MAGNITUDE:
            raise _InvalidInputError(f"end-effector position {p_WE} is implausibly far")
        if m and np.abs(packed[:, 0:9]).max() > _MAX_MAGNITUDE:
            j = int(np.argmax(np.abs(packed[:, 0:9]).max(axis=1)))
            raise _InvalidInputError(
                f"obstacle {names[j]!r} has an implausible centre, size or velocity"
            )
        centers, velocities = packed[:, 0:3], packed[:, 6:9]
        shapes = packed[:, 9:18].reshape(m, 3, 3)
        # Normalised actions beyond [-1, 1] are clipped by the controller anyway.
        nominal = np.minimum(np.maximum(nominal, -1.0), 1.0)  # np.clip is slow on small arrays
        return nominal, p_WE, R_WE, names, centers, shapes, velocities

    def _first_normals(self, body, p, obstacles, starts, fresh):
        """Starts for the pairs of part p with obstacles seen for the first time (rows of
        `starts` where `fresh`)."""
        cfg = self.config
        m = len(obstacles)
        c_R, Q_R = body.c[p], body.Q[p]
        centers = np.array([o.ellipsoid.center for o in obstacles]).reshape(m, 3)
        shapes = np.array([o.ellipsoid.shape_matrix for o in obstacles]).reshape(m, 3, 3)
        index = np.flatnonzero(fresh)
        sub_n, sub_h = np.empty((len(index), 3)), np.empty(len(index))
        sub_starts = np.array(c_R - centers[index]).reshape(len(index), 3)
        _kernels.best_normals(
            c_R,
            Q_R,
            np.ascontiguousarray(centers[index]),
            np.ascontiguousarray(shapes[index]),
            sub_starts,
            np.full(len(index), np.inf),
            cfg.normal_iterations,
            cfg.initial_normal == "separating",
            sub_n,
            sub_h,
        )
        for k, j in enumerate(index):
            starts[j] = sub_n[k]
            if cfg.initial_normal == "separating" and sub_h[k] < 0.0:
                # No separating plane found by ascent: ask the SOCP whether one exists.
                robot = self._robot_ellipsoid(c_R, body.R[p], body.a[p], Q_R)
                try:
                    h_best, n_best = max_barrier(robot, obstacles[j].ellipsoid)
                except RuntimeError as error:
                    logger.warning("obstacle %r: %s", obstacles[j].name, error)
                    continue
                if h_best > sub_h[k]:
                    starts[j] = n_best

    def _best_normals(self, c, Q, centers, shapes, starts, targets, multistart, n, h):
        """best_normals for every part p (centre c[p], shape Q[p]) against every obstacle, the
        pairs stacked part by part into n (P * m, 3) and h (P * m,)."""
        _kernels.part_best_normals(
            c, Q, centers, shapes, starts, targets, self.config.normal_iterations, multistart,
            n, h,
        )  # fmt: skip

    def _pair_keys(self, body, names) -> list[str]:
        """The normals' keys of every (part, obstacle) pair, part by part; remembered per set of
        names (building 80 keys each step cost more than the QP's solve)."""
        cache_key = (body.names, names) if body.keyed else names
        keys = self._keys.get(cache_key)
        if keys is None:
            if len(self._keys) >= 256:
                self._keys.clear()
            P = len(body.names)
            keys = self._keys[cache_key] = [body.key(p, name) for p in range(P) for name in names]
        return keys

    def _certify(self, step, body, p_WE, R_WE, geometry):
        """The exact certificate of one step (dc, dtheta): (passed, h_next - margin, normals at
        the next pose), per (part, obstacle) pair."""
        cfg = self.config
        centers_next, shapes, n_now, targets = geometry
        c_next, Q_next = body.moved(step, p_WE, R_WE)
        n_next, h_next = np.empty_like(n_now), np.empty(len(targets))
        self._best_normals(
            c_next, Q_next, centers_next, shapes, n_now, targets + cfg.safety_margin, False,
            n_next, h_next,
        )  # fmt: skip
        H_next = h_next - cfg.safety_margin
        return bool(np.all(H_next >= targets)), H_next, n_next

    def _plant_drift(self, end_effector_velocity) -> np.ndarray:
        """The motion [m, rad] the plant makes over the step on a zero command."""
        if self.config.plant == "kinematic":
            return np.zeros(_ACTION_DOFS)
        if end_effector_velocity is None:
            raise _InvalidInputError("plant 'osc' needs the end effector's velocity [v_WE; w_WE]")
        velocity = np.asarray(end_effector_velocity, dtype=float).reshape(-1)
        if velocity.shape != (_ACTION_DOFS,) or not np.all(np.isfinite(velocity)):
            raise _InvalidInputError(
                f"end-effector velocity must be 6 finite numbers [v_WE; w_WE], got {velocity}"
            )
        if np.abs(velocity).max() > _MAX_SPEED:
            raise _InvalidInputError(f"end-effector velocity {velocity} is implausibly fast")
        return self._plant_gains[1] * velocity

    def _filter(
        self, nominal_action, p_WE, R_WE, obstacles, normals, start, ee_shape=None,
        robot_parts=None, end_effector_velocity=None,
    ) -> FilterResult:  # fmt: skip
        cfg = self.config
        nominal, p_WE, R_WE, names, centers, shapes, velocities = self._validated_inputs(
            nominal_action, p_WE, R_WE, obstacles
        )
        if robot_parts is not None:
            body = _Body.from_parts(robot_parts, p_WE, R_WE)
        elif cfg.robot_body != "end_effector":
            raise _InvalidInputError(f"robot body {cfg.robot_body!r}: no parts given")
        else:
            ee_semi_axes, p_EC = self._ee_shape(ee_shape)
            body = _Body.end_effector(p_WE, R_WE, ee_semi_axes, p_EC)
        # Steps are the motion E makes over the control step [m, rad]: the commanded delta
        # itself for the kinematic plant, alpha times it plus the carried drift for the OSC's.
        # The action box in that motion, and a certified motion's normalised command:
        alpha, drift = self._plant_gains[0], self._plant_drift(end_effector_velocity)
        motion_lo = drift - alpha * self._action_bound
        motion_hi = drift + alpha * self._action_bound
        x_nominal = alpha * nominal[:_ACTION_DOFS] * self._action_bound + drift

        def command(step):
            return np.minimum(np.maximum((step - drift) / (alpha * self._action_bound), -1.0), 1.0)

        def within_box(step):
            return bool(np.all(step >= motion_lo - 1e-12) and np.all(step <= motion_hi + 1e-12))

        m, P = len(names), len(body.names)
        K = P * m  # (part, obstacle) pairs, part by part
        self._step_solver_failures = []
        if m == 0:
            status = FilterStatus(
                solver=self.solver_name,
                solve_time_s=time.perf_counter() - start,
                part_names=body.names,
            )
            return FilterResult(nominal, normals, status, x_nominal.copy())
        certify_start = time.perf_counter()
        pair_part = np.repeat(np.arange(P), m)
        pair_names = tuple(names) * P

        # 1. Each normal at its best separating direction now, warm-started from the carried one.
        keys = self._pair_keys(body, names)
        starts = np.array([normals.get(key, _NO_NORMAL) for key in keys]).reshape(K, 3)
        fresh = ~np.isfinite(starts).all(axis=1)
        for p in range(P):
            rows = slice(p * m, (p + 1) * m)
            if fresh[rows].any():
                part_starts = starts[rows]
                self._first_normals(body, p, obstacles, part_starts, fresh[rows])
                starts[rows] = part_starts
        n_now, h_now = np.empty((K, 3)), np.empty(K)
        # With several parts most pairs are far apart: their ascent stops once h proves them
        # FAR_APART (a lower bound is all the rows and the certificate need there).
        refine_to = np.full(K, FAR_APART if body.keyed else np.inf)
        self._best_normals(body.c, body.Q, centers, shapes, starts, refine_to, True, n_now, h_now)
        H_now = h_now - cfg.safety_margin
        # What the next pose must certify: the discrete CBF condition where H >= 0, and no
        # deepening where it is not (zero motion passes both for static obstacles); inside the
        # margin, with a recovery step, a gain of that much towards the margin's edge.
        inside = H_now < 0.0
        targets = np.where(inside, H_now, (1.0 - cfg.gamma) * H_now) - 1e-12
        recovery = np.where(inside, np.minimum(-H_now, cfg.recovery_step), 0.0)
        dt = cfg.time_step if cfg.use_obstacle_velocity else 0.0
        centers_next = centers + velocities * dt
        geometry = (centers_next, shapes, n_now, targets + recovery)
        certify_time = time.perf_counter() - certify_start

        def certify(step, geometry=geometry):
            nonlocal certify_time
            t0 = time.perf_counter()
            verdict = self._certify(step, body, p_WE, R_WE, geometry)
            certify_time += time.perf_counter() - t0
            return verdict

        def per_obstacle(values):
            """Each obstacle's smallest value over the parts, and that part's name."""
            grid = np.asarray(values).reshape(P, m)
            closest = np.argmin(grid, axis=0)
            return tuple(grid.min(axis=0).tolist()), tuple(body.names[p] for p in closest)

        barrier_values, barrier_parts = per_obstacle(H_now)
        base = dict(
            obstacle_names=names,
            barrier_values=barrier_values,
            part_names=body.names,
            barrier_parts=barrier_parts,
            planes=SeparatingPlanes(n_now, body.c, body.Q, centers, shapes),
        )

        def active(slack):
            tight = np.flatnonzero(slack < 1e-6)
            return dict(
                active_obstacles=tuple(pair_names[k] for k in tight),
                active_parts=tuple(body.names[pair_part[k]] for k in tight),
            )

        def certified(step, normalised, certificate, H_next, n_next, **fields):
            new_normals = dict(normals)
            new_normals.update(zip(keys, n_next, strict=True))
            action = nominal.copy()  # keeps the gripper command
            action[:_ACTION_DOFS] = normalised
            status = FilterStatus(
                **base,
                solver=fields.pop("solver", self.solver_name),
                solve_time_s=time.perf_counter() - start,
                intervention=math.dist(step, x_nominal),
                certificate=certificate,
                predicted_barrier_values=per_obstacle(H_next)[0],
                added_rotation=added_rotation(step[_ROTATION], x_nominal[_ROTATION]),
                certificate_time_s=certify_time,
                solver_failures=tuple(self._step_solver_failures),
                **fields,
            )
            decision = np.concatenate([step, (n_next - n_now).reshape(-1)])
            return FilterResult(action, new_normals, status, decision)

        # 2. The policy's own action, if it is certified.
        if cfg.skip_solve_when_nominal_safe:
            ok, H_next, n_next = certify(x_nominal)
            if ok:
                return certified(x_nominal, nominal[:_ACTION_DOFS], "nominal", H_next, n_next)

        # 3. The QP over the whole step, its solution certified. Each pair's row is first
        # order in its part's motion: about E for a rigid part (lever arm c - p_WE), about the
        # part's centre then through J_PE for the others.
        rows = np.empty((K, _ACTION_DOFS))
        scratch_n, scratch_h = np.empty((K, 3)), np.empty(K)
        grad_normal, lower = np.empty((K, 3)), np.empty(K)
        finite = True
        for p in range(P):
            block = slice(p * m, (p + 1) * m)
            lever_arm = body.c[p] - p_WE if body.rigid[p] else np.zeros(3)
            finite &= _kernels.cbf_rows(
                body.c[p],
                body.Q[p],
                lever_arm,
                centers,
                shapes,
                velocities,
                n_now[block],
                cfg.gamma,
                cfg.safety_margin,
                cfg.time_step,
                cfg.use_obstacle_velocity,
                scratch_n[block],
                scratch_h[block],
                rows[block],
                grad_normal[block],
                lower[block],
            )
            if not body.rigid[p]:
                rows[block] = rows[block] @ body.J[p]
        if not finite:
            raise _InvalidInputError("non-finite CBF coefficients (check obstacle and pose inputs)")
        # Inside the margin the row asks for no deepening (or the recovery step) rather than
        # the rate gamma.
        lower = np.where(inside, lower + cfg.gamma * H_now, lower) + recovery + _ROW_TIGHTENING
        rotation_lo = np.maximum(
            motion_lo[_ROTATION],
            np.minimum(0.0, x_nominal[_ROTATION]) - self._added_rotation_bound,
        )
        rotation_hi = np.minimum(
            motion_hi[_ROTATION],
            np.maximum(0.0, x_nominal[_ROTATION]) + self._added_rotation_bound,
        )
        box_lo = np.concatenate([motion_lo[_TRANSLATION], rotation_lo])
        box_hi = np.concatenate([motion_hi[_TRANSLATION], rotation_hi])
        failures = []
        x, slack, violation, failure = self._solve(
            self._hessian_head,
            x_nominal,
            rows,
            lower,
            box_lo,
            box_hi,
            x_nominal[_ROTATION],
        )
        held_rotations = []
        if not failure:
            ok, H_next, n_next = certify(x)
            if ok:
                return certified(
                    x,
                    command(x),
                    "qp",
                    H_next,
                    n_next,
                    solved=True,
                    solver=self._last_solver_name,
                    max_violation=violation,
                    **active(slack),
                )
            failures.append(f"QP step not certified (min h_next - margin {H_next.min():.2e})")
            held_rotations.append(x[_ROTATION])
        else:
            failures.append(failure)

        # 4. The rotation held (the QP's, the policy's, none), the translation re-solved with
        # exact rows: with R_next and the normals fixed, h_next(n) = h_rot(n) + n . dc for the
        # rigid parts. A link's rotation also follows dc: its rows take it at the last guess of
        # dc (zero, then the solution), up to `link_passes` times, each certified exactly.
        held_rotations += [x_nominal[_ROTATION], np.zeros(3)]

        def held_rotation(geometry, certificate):
            """The held-rotation re-solves against `geometry`'s targets: a certified result, or
            None."""
            tried = []
            link_passes = 1 if body.all_rigid else 3
            last = None  # the last re-solved translation and its solver
            for rotation in held_rotations:
                if any(np.array_equal(rotation, other) for other in tried):
                    continue
                if not within_box(np.concatenate([drift[_TRANSLATION], rotation])):
                    continue  # a rotation the command cannot make (the drift's, say)
                tried.append(rotation)
                dc_guess = np.zeros(3)
                for _ in range(link_passes):
                    step = self._translation_step(
                        rotation, dc_guess, x_nominal, p_WE, R_WE, body, geometry,
                        motion_lo[_TRANSLATION], motion_hi[_TRANSLATION],
                    )  # fmt: skip
                    if step is None:
                        break
                    dc, slack, violation, name = step
                    last = (dc, name)
                    full = np.concatenate([dc, rotation])
                    ok, H_next, n_next = certify(full, geometry)
                    if ok:
                        self._step_solver_failures += failures  # why the full step was not taken
                        return certified(
                            full,
                            command(full),
                            certificate,
                            H_next,
                            n_next,
                            solved=True,
                            solver=name,
                            max_violation=violation,
                            **active(slack),
                        )
                    dc_guess = dc
            if not body.all_rigid and last is not None:
                # A link's rotation follows dc, so its re-solved rows are not exact: the last
                # translation (with no rotation) is shortened towards zero, which static
                # obstacles always certify (without a recovery step).
                dc, name = last
                for scale in (0.5, 0.25, 0.0):
                    full = np.concatenate([scale * dc, np.zeros(3)])
                    if not within_box(full):
                        continue
                    ok, H_next, n_next = certify(full, geometry)
                    if ok:
                        self._step_solver_failures += failures
                        return certified(
                            full, command(full), certificate, H_next, n_next,
                            solved=True, solver=name,
                        )  # fmt: skip
            return None

        result = held_rotation(geometry, "held_rotation")
        if result is None and recovery.any():
            # No step recovers the recovery step from every pair inside the margin (squeezed
            # between obstacles, say): one that does not deepen any is the next best.
            failures.append("no step recovers the recovery step")
            plain = (centers_next, shapes, n_now, targets)
            result = held_rotation(plain, "no_recovery")
            if result is None:
                # Standing still: static obstacles always certify it (the re-solves' rows are
                # tightened, so a squeeze with no slack at all leaves them infeasible).
                still = np.zeros(_ACTION_DOFS)
                ok = within_box(still)  # with the OSC's drift, standing still may be out of reach
                if ok:
                    ok, H_next, n_next = certify(still, plain)
                if ok:
                    self._step_solver_failures += failures
                    result = certified(
                        still, command(still), "no_recovery", H_next, n_next, solved=True
                    )
        if result is not None:
            return result
        failures.append("no certified step with the rotation held")
        new_normals = dict(normals)
        new_normals.update(zip(keys, n_now, strict=True))
        return self._emergency_stop(
            nominal,
            new_normals,
            "; ".join(failures),
            start,
            solved=True,
            certificate_time_s=certify_time,
            **base,
        )

    def _translation_step(
        self, rotation, dc_guess, x_nominal, p_WE, R_WE, body, geometry, dc_lo, dc_hi
    ):
        """The translation in [dc_lo, dc_hi] closest to the nominal whose rows are exact for the
        held rotation (for the rigid parts; a link's rotation taken at `dc_guess`): (dc, row
        slack, violation, solver name), or None when infeasible or failed."""
        cfg = self.config
        centers_next, shapes, n_now, targets = geometry
        c_rot, Q_rot, maps = body.held_rotation(rotation, dc_guess, p_WE, R_WE)
        K, m = len(targets), len(centers_next)
        n_rot, h_rot = np.empty((K, 3)), np.empty(K)
        self._best_normals(c_rot, Q_rot, centers_next, shapes, n_now, np.full(K, np.inf),
                           False, n_rot, h_rot)  # fmt: skip
        # n . (M dc) >= margin + target - h_rot(n), M the part's dc -> centre map.
        lower = cfg.safety_margin + targets - h_rot + _ROW_TIGHTENING
        dc_nominal = x_nominal[_TRANSLATION]
        if body.all_rigid:
            rows = n_rot
        else:
            rows = np.einsum("pjk,pkl->pjl", n_rot.reshape(len(maps), m, 3), maps).reshape(K, 3)
        if not (np.isfinite(rows).all() and np.isfinite(lower).all()):
            return None
        # Three variables and an identity Hessian: an exact dual active-set method takes
        # microseconds where OSQP and Clarabel took milliseconds on the nearly infeasible ones.
        C = np.concatenate([rows, self._box_rows])
        d = np.concatenate([lower, dc_lo, -dc_hi])
        dc = np.empty(3)
        outcome = _kernels.projection_qp(dc_nominal, C, d, dc)
        if outcome == _kernels.PROJECTION_INFEASIBLE:
            return None
        if outcome == _kernels.PROJECTION_SOLVED:
            slack = rows @ dc - lower
            return dc, slack, max(0.0, float(-slack.min())), "active_set"
        self._step_solver_failures.append("iteration limit (active_set)")
        dc, slack, violation, failure = self._solve(
            np.full(3, 2.0), dc_nominal, rows, lower, dc_lo, dc_hi
        )
        if failure:
            return None
        return dc, slack, violation, self._last_solver_name

    def _program_for(self, num_vars: int, num_rows: int, trust_region: bool) -> _Program:
        key = (num_vars, num_rows)
        program = self._programs.get(key)
        if program is None:
            program = _Program(num_vars, num_rows, trust_region)
            self._programs[key] = program
        return program

    def _solve(self, hessian_diagonal, x_nominal, rows, lower, box_lo, box_hi, rotation=None):
        """min sum_k H_kk / 2 (x_k - x_nominal_k)^2 s.t. rows x >= lower, box_lo <= x <= box_hi,
        and, given the policy's `rotation` (x is then the full step), dtheta within
        max_added_rotation of s * rotation for some s in [0, 1].

        Rows that hold everywhere in the box are dropped before solving (they cannot bind).
        Returns (x, slack of every row, max violation, failure reason or '').
        """
        cfg = self.config
        # The smallest value each row takes over the box.
        row_minimum = np.minimum(rows * box_lo, rows * box_hi).sum(axis=1)
        binding = np.flatnonzero(row_minimum < lower)
        x_free = np.minimum(np.maximum(x_nominal, box_lo), box_hi)
        if len(binding) == 0:
            return x_free, rows @ x_free - lower, 0.0, ""
        A, b = rows[binding], lower[binding]
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            # A NaN in a Drake solver's coefficients raises SystemExit: never send one.
            return None, None, 0.0, "non-finite QP coefficients"
        num_vars = len(x_nominal)
        trust_region = rotation is not None
        # Solved in y = x / D with D = (H / 2)^(-1/2), so that the cost is |y - y_nominal|^2:
        # an identity Hessian keeps ADMM (OSQP) from crawling along the cheap rotation.
        D = 1.0 / np.sqrt(0.5 * hessian_diagonal)
        if cfg.compiled_qp:
            x = np.empty(num_vars)
            outcome = _kernels.step_qp(
                A, b, D, x_nominal, box_lo, box_hi,
                rotation if trust_region else _NO_ROTATION, self._added_rotation_bound,
                _SCALE_WEIGHT, x,
            )  # fmt: skip
            if outcome == _kernels.PROJECTION_SOLVED:
                x = np.minimum(np.maximum(x, box_lo), box_hi)
                slack = rows @ x - lower
                violation = max(0.0, float(-slack.min()))
                if violation <= cfg.constraint_tolerance:
                    self._last_solver_name = "active_set"
                    return x, slack, violation, ""
                self._step_solver_failures.append(
                    f"solution violates its constraints by {violation:.2e} (active_set)"
                )
            elif outcome == _kernels.PROJECTION_FAILED:
                self._step_solver_failures.append("iteration limit (active_set)")
        program = self._program_for(num_vars, len(binding), trust_region)
        y_nominal = x_nominal / D
        Q, q = self._identity2[num_vars], -2.0 * y_nominal
        y_lo, y_hi, y_start = box_lo / D, box_hi / D, x_free / D
        A_scaled = A * D
        if trust_region:
            # The scale s: unscaled, with a tiny pull towards 1 so the minimiser is unique.
            Q, q = self._identity2_trust, np.append(q, -_SCALE_WEIGHT)
            y_lo, y_hi, y_start = (
                np.append(y_lo, 0.0),
                np.append(y_hi, 1.0),
                np.append(y_start, 1),
            )
            A_scaled = np.hstack([A_scaled, np.zeros((len(binding), 1))])
            trust_A = program.trust_A
            trust_A[:, 3:6] = np.diag(D[_ROTATION])
            trust_A[:, 6] = -rotation
            bound = np.full(3, self._added_rotation_bound)
            program.trust.evaluator().UpdateCoefficients(trust_A, -bound, bound)
        program.cost.evaluator().UpdateCoefficients(Q, q, 0.0, is_convex=True)
        program.rows.evaluator().UpdateCoefficients(A_scaled, b, program.upper)
        program.box.evaluator().set_bounds(y_lo, y_hi)
        attempts = [(self.solver, self.solver_options, self.solver_name)]
        if self._fallback is not None:
            attempts.append(self._fallback)
            if trust_region and 0 <= cfg.interior_point_above_rows < len(binding):
                attempts.reverse()
        failures = []
        for solver, options, name in attempts:
            result = solver.Solve(program.prog, y_start, options)
            if not result.is_success():
                failures.append(f"{result.get_solution_result().name} ({name})")
                if result.get_solution_result() in _INFEASIBLE:
                    break  # both solvers certify infeasibility; a second opinion cost ~3 ms
                continue
            x = result.get_x_val()[:num_vars] * D
            if not np.isfinite(x.sum()):
                failures.append(f"non-finite solution ({name})")
                continue
            x = np.minimum(np.maximum(x, box_lo), box_hi)
            slack = rows @ x - lower
            violation = max(0.0, float(-slack.min()))
            if violation > cfg.constraint_tolerance:
                failures.append(f"solution violates its constraints by {violation:.2e} ({name})")
                continue
            if failures:
                logger.info("CBF-QP: %s; %s solved it", failures[0], name)
                self._step_solver_failures += failures
            self._last_solver_name = name
            return x, slack, violation, ""
        return None, None, 0.0, "QP " + "; ".join(failures)
