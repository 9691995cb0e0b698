"""Choosing a Drake QP solver by name or by instance, with options tight enough for CBF rows."""

from __future__ import annotations

from collections.abc import Mapping

from pydrake.solvers import (
    ClarabelSolver,
    GurobiSolver,
    MosekSolver,
    OsqpSolver,
    ScsSolver,
    SolverInterface,
    SolverOptions,
)

_SOLVERS = {
    "osqp": OsqpSolver,
    "clarabel": ClarabelSolver,
    "scs": ScsSolver,
    "mosek": MosekSolver,
    "gurobi": GurobiSolver,
}

# OSQP's default eps (1e-3) lets CBF rows be violated by ~4e-4; 1e-6 keeps them below ~2e-7.
# Polishing is off: it prints to stdout on every solve and the tolerance alone suffices.
_DEFAULT_OPTIONS = {
    "osqp": {
        "eps_abs": 1e-7,
        "eps_rel": 1e-7,
        "polishing": 0,
        # The normal-increment variables are weakly weighted; rho = 1 cut ADMM iterations on
        # our CBF problems from ~275 to ~75 (10 obstacles) against the default 0.1.
        "rho": 1.0,
        # Adapt rho every 25 iterations instead of OSQP's timing-based default, which makes the
        # iterates machine-dependent and stalled some of our instances at the iteration limit.
        "adaptive_rho_interval": 25,
        # An iteration budget: a step's QP has at most seven variables, and OSQP converges on
        # it in tens to hundreds of iterations; the 20,000 before took ~20 ms to fail on the
        # hard instances that Clarabel then solved (or proved infeasible) in under a millisecond.
        "max_iter": 4000,
        "verbose": 0,
    },
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000},
    # Clarabel converges on the filter's QPs in 7-15 iterations; on some infeasible ones it ran
    # to its default limit (200, ~3 ms) without a certificate, where OSQP then proved
    # infeasibility at once. 50 bounds that time.
    "clarabel": {"max_iter": 50},
    "mosek": {},
    "gurobi": {},
}


def solver_names() -> tuple[str, ...]:
    return tuple(_SOLVERS)


def available_solver_names() -> tuple[str, ...]:
    """Names of the solvers that are compiled in and enabled (licensed) here."""
    names = []
    for name, solver_class in _SOLVERS.items():
        solver = solver_class()
        if solver.available() and solver.enabled():
            names.append(name)
    return tuple(names)


def make_solver(
    solver: str | SolverInterface, options: Mapping[str, object] | SolverOptions | None = None
) -> tuple[SolverInterface, SolverOptions, str]:
    """Returns (solver instance, its SolverOptions, display name).

    Args:
        solver: a name from `solver_names()` or any Drake `SolverInterface` instance.
        options: extra options for that solver, merged over the defaults for named solvers; a
            `SolverOptions` is used as given.

    Raises:
        ValueError: unknown name, or a solver that is not available or not licensed here.
    """
    if isinstance(solver, str):
        key = solver.lower()
        if key not in _SOLVERS:
            raise ValueError(f"unknown QP solver {solver!r}; choose one of {', '.join(_SOLVERS)}")
        instance = _SOLVERS[key]()
        defaults = dict(_DEFAULT_OPTIONS[key])
    elif isinstance(solver, SolverInterface):
        instance, key, defaults = solver, solver.solver_id().name(), {}
    else:
        raise ValueError(f"solver must be a name or a pydrake SolverInterface, got {type(solver)}")
    if not instance.available():
        raise ValueError(f"QP solver {key!r} is not compiled into this Drake build")
    if not instance.enabled():
        raise ValueError(f"QP solver {key!r} is not enabled (is its licence set up?)")

    if isinstance(options, SolverOptions):
        return instance, options, key
    solver_options = SolverOptions()
    merged = {**defaults, **dict(options or {})}
    for option_name, value in merged.items():
        # Drake's option types are int, float or str; Python bools would be rejected.
        if isinstance(value, bool):
            value = int(value)
        solver_options.SetOption(instance.solver_id(), option_name, value)
    return instance, solver_options, key
