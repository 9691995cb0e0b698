"""The main entry point: `python -m knows_drake.run --level II`.

The SafeLIBERO benchmark runner is not in this release yet; until it is, this runs the CBF-QP
filter demo (a kinematic end effector sent through static obstacle ellipsoids, simulated as a
Drake diagram) and prints its summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

LEVELS = ("I", "II", "III")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m knows_drake.run", description="Run KNOWS (currently: the filter demo)."
    )
    parser.add_argument("--level", default="II", help="safety level: I, II or III")
    parser.add_argument("--solver", default="osqp", help="QP solver: osqp, clarabel, scs, ...")
    parser.add_argument("--steps", type=int, default=100, help="control steps (20 Hz)")
    args = parser.parse_args(argv)
    if args.level not in LEVELS:
        parser.error(f"unknown level {args.level!r}; choose one of {', '.join(LEVELS)}")
    if args.steps <= 0:
        parser.error("--steps must be positive")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from knows_drake.cbf import solver_names
    from knows_drake.diagrams import filter_demo

    if args.solver.lower() not in solver_names():
        print(
            f"error: unknown solver {args.solver!r}; choose one of {', '.join(solver_names())}",
            file=sys.stderr,
        )
        return 2
    print(
        f"Level {args.level}: the SafeLIBERO benchmark is not available yet; running the CBF-QP "
        "filter demo (kinematic end effector, static obstacle ellipsoids)."
    )
    scenario = dataclasses.replace(filter_demo.FilterDemoScenario(), steps=args.steps)
    try:
        result = filter_demo.run(scenario=scenario, solver=args.solver)
    except ValueError as error:  # e.g. a solver that is not licensed here
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(filter_demo.summarize(result, scenario))
    return 0


if __name__ == "__main__":
    sys.exit(main())
