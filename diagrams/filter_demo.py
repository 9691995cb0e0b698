"""The filter demo: goal-reaching nominal policy -> CbfQpFilter -> kinematic end effector.

A point end effector is sent at a goal whose straight-line path cuts through static obstacle
ellipsoids; the filter makes it slide around them.

    python -m knows_drake.diagrams.filter_demo --solver clarabel
"""

# No `from __future__ import annotations` here: pydrake's YAML loader reads the dataclass
# field types, which must stay real types rather than strings.
import argparse
import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource

from knows_drake.cbf import CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.systems.cbf_qp_filter import CbfQpFilter
from knows_drake.systems.kinematic import GoalReachingPolicy, KinematicEndEffector


@dataclass
class ObstacleSpec:
    """A static obstacle ellipsoid: name, centre p_WO, semi-axes and roll-pitch-yaw [rad]."""

    name: str = "obstacle"
    center: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    semi_axes: list[float] = field(default_factory=lambda: [0.08, 0.05, 0.10])
    rpy: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.3])

    def to_obstacle(self) -> Obstacle:
        R_WO = RollPitchYaw(self.rpy).ToRotationMatrix().matrix()
        return Obstacle(self.name, Ellipsoid(self.center, R_WO, self.semi_axes))


@dataclass
class FilterDemoScenario:
    """Everything the demo needs; loadable from YAML with `yaml_load_typed`."""

    p_WE0: list[float] = field(default_factory=lambda: [-0.35, 0.0, 0.0])
    p_WG: list[float] = field(default_factory=lambda: [0.30, 0.06, 0.02])
    obstacles: list[ObstacleSpec] = field(
        default_factory=lambda: [
            ObstacleSpec(),
            ObstacleSpec("box", center=[0.15, -0.16, 0.0], semi_axes=[0.05, 0.05, 0.05]),
        ]
    )
    steps: int = 100
    control_period: float = 0.05
    filter: CbfQpConfig = field(default_factory=lambda: CbfQpConfig(ee_semi_axes=[0.02] * 3))


@dataclass(frozen=True)
class FilterDemoResult:
    """One row per control step k (time k * control_period)."""

    times: np.ndarray
    positions: np.ndarray  # p_WE at step k, before the step's action
    nominal_actions: np.ndarray
    safe_actions: np.ndarray
    barrier_values: np.ndarray  # (steps, obstacles)
    emergency_stops: np.ndarray  # (steps,) bool
    obstacle_names: tuple[str, ...]
    solver: str


def MakeFilterDemoDiagram(
    scenario: FilterDemoScenario, *, solver=None, solver_options=None
) -> Diagram:
    """Wires policy -> filter -> kinematic end effector, with the obstacles as a constant."""
    builder = DiagramBuilder()
    obstacles = tuple(spec.to_obstacle() for spec in scenario.obstacles)
    obstacle_source = builder.AddNamedSystem(
        "obstacles", ConstantValueSource(AbstractValue.Make(obstacles))
    )
    X_WE0 = RigidTransform(np.asarray(scenario.p_WE0, dtype=float))
    end_effector = builder.AddNamedSystem(
        "end_effector", KinematicEndEffector(X_WE0, control_period=scenario.control_period)
    )
    policy = builder.AddNamedSystem("policy", GoalReachingPolicy(scenario.p_WG))
    cbf_filter = builder.AddNamedSystem(
        "cbf_qp_filter",
        CbfQpFilter(
            scenario.filter,
            solver=solver,
            solver_options=solver_options,
            control_period=scenario.control_period,
        ),
    )
    builder.Connect(end_effector.GetOutputPort("X_WE"), policy.GetInputPort("X_WE"))
    builder.Connect(
        policy.GetOutputPort("nominal_action"), cbf_filter.GetInputPort("nominal_action")
    )
    builder.Connect(end_effector.GetOutputPort("X_WE"), cbf_filter.GetInputPort("X_WE"))
    builder.Connect(obstacle_source.get_output_port(), cbf_filter.GetInputPort("obstacles"))
    builder.Connect(cbf_filter.GetOutputPort("safe_action"), end_effector.GetInputPort("action"))
    builder.ExportOutput(cbf_filter.GetOutputPort("status"), "filter_status")
    builder.ExportOutput(cbf_filter.GetOutputPort("safe_action"), "safe_action")
    builder.ExportOutput(policy.GetOutputPort("nominal_action"), "nominal_action")
    builder.ExportOutput(end_effector.GetOutputPort("X_WE"), "X_WE")
    return builder.Build()


def run(*, scenario: FilterDemoScenario, solver=None, solver_options=None) -> FilterDemoResult:
    """Simulates the demo diagram for `scenario.steps` control steps."""
    diagram = MakeFilterDemoDiagram(scenario, solver=solver, solver_options=solver_options)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    simulator.Initialize()
    ports = {
        name: diagram.GetOutputPort(name)
        for name in ("X_WE", "nominal_action", "safe_action", "filter_status")
    }
    rows = {name: [] for name in ports}
    for k in range(scenario.steps):
        # AdvanceTo(t_k) stops before the periodic updates at t_k (but at t = 0, where nothing
        # has run yet, it would run them): the outputs show step k's observation and action.
        if k > 0:
            simulator.AdvanceTo(k * scenario.control_period)
        for name, port in ports.items():
            # Eval returns a reference into the cache, which later steps overwrite: copy.
            rows[name].append(copy.copy(port.Eval(context)))
    statuses = rows["filter_status"]
    names = tuple(spec.name for spec in scenario.obstacles)
    solver_name = diagram.GetSubsystemByName("cbf_qp_filter").qp.solver_name
    return FilterDemoResult(
        times=np.arange(scenario.steps) * scenario.control_period,
        positions=np.array([X.translation() for X in rows["X_WE"]]),
        nominal_actions=np.array(rows["nominal_action"]),
        safe_actions=np.array(rows["safe_action"]),
        barrier_values=np.array(
            [s.barrier_values if s.barrier_values else [np.nan] * len(names) for s in statuses]
        ),
        emergency_stops=np.array([s.emergency_stop for s in statuses]),
        obstacle_names=names,
        solver=solver_name,
    )


def load_scenario(path: str | None) -> FilterDemoScenario:
    if path is None:
        return FilterDemoScenario()
    return yaml_load_typed(schema=FilterDemoScenario, filename=path)


def summarize(result: FilterDemoResult, scenario: FilterDemoScenario) -> str:
    distance = np.linalg.norm(result.positions[-1] - np.asarray(scenario.p_WG))
    lines = [
        f"solver {result.solver}: {len(result.times)} steps, "
        f"{int(result.emergency_stops.sum())} emergency stops, final distance to goal "
        f"{distance * 100:.1f} cm",
    ]
    for j, name in enumerate(result.obstacle_names):
        lines.append(f"  min h({name}) = {np.nanmin(result.barrier_values[:, j]) * 100:.2f} cm")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", help="YAML file with a FilterDemoScenario")
    parser.add_argument("--solver", default=None, help="osqp, clarabel, scs, mosek, gurobi")
    parser.add_argument("--steps", type=int, default=None)
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.steps is not None:
        scenario = dataclasses.replace(scenario, steps=args.steps)
    result = run(scenario=scenario, solver=args.solver)
    print(summarize(result, scenario))
    return result


if __name__ == "__main__":
    main()
