"""Control-barrier-function safety filter (framework-free)."""

from knows_drake.cbf.actions import ACTION_SIZE, OscActionScaling, emergency_stop_action
from knows_drake.cbf.barrier import (
    BarrierEvaluation,
    barrier_value,
    evaluate_barrier,
    initial_normal,
    max_barrier,
    separating_normal,
)
from knows_drake.cbf.qp import (
    CbfQp,
    CbfQpConfig,
    FilterResult,
    FilterStatus,
    Obstacle,
    SeparatingPlanes,
)
from knows_drake.cbf.solvers import available_solver_names, make_solver, solver_names

__all__ = [
    "ACTION_SIZE",
    "BarrierEvaluation",
    "CbfQp",
    "CbfQpConfig",
    "FilterResult",
    "FilterStatus",
    "Obstacle",
    "OscActionScaling",
    "SeparatingPlanes",
    "available_solver_names",
    "barrier_value",
    "emergency_stop_action",
    "evaluate_barrier",
    "initial_normal",
    "make_solver",
    "max_barrier",
    "separating_normal",
    "solver_names",
]
