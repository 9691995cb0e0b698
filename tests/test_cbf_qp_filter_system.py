import dataclasses

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle, available_solver_names
from knows_drake.diagrams.filter_demo import FilterDemoScenario, MakeFilterDemoDiagram, run
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import rollout_goal_reaching
from knows_drake.systems.cbf_qp_filter import CbfQpFilter

SCENARIO = FilterDemoScenario()


def test_filter_adds_no_tick_of_lag():
    """The Drake diagram reproduces the plain loop p_{k+1} = p_k + filter(policy(p_k)) exactly;
    a filter that lagged one tick would act on p_{k-1} and diverge from it."""
    result = run(scenario=SCENARIO)
    reference = rollout_goal_reaching(
        CbfQp(SCENARIO.filter),
        p_WE0=SCENARIO.p_WE0,
        p_WG=SCENARIO.p_WG,
        obstacles=[spec.to_obstacle() for spec in SCENARIO.obstacles],
        steps=SCENARIO.steps,
    )
    np.testing.assert_allclose(result.positions, reference.positions[:-1], atol=1e-12)
    np.testing.assert_allclose(result.safe_actions, reference.safe_actions, atol=1e-12)
    # The demo does make the filter work: it brakes and steers somewhere.
    assert np.abs(result.safe_actions - result.nominal_actions).max() > 0.1
    assert not result.emergency_stops.any()
    assert np.linalg.norm(result.positions[-1] - SCENARIO.p_WG) < 0.01


def test_every_available_solver_gives_the_same_safe_actions():
    # Each solver every step, through the MathematicalProgram (no compiled first try).
    scenario = dataclasses.replace(
        SCENARIO, filter=dataclasses.replace(SCENARIO.filter, compiled_qp=False)
    )
    results = {name: run(scenario=scenario, solver=name) for name in available_solver_names()}
    assert {"osqp", "clarabel", "scs"} <= set(results)
    reference = results["clarabel"]  # interior point: the most accurate here
    # 1e-3 of a unit action is 50 um and 0.5 mrad per step: first-order methods (OSQP, SCS) stop
    # on residuals, and near the optimum the cost is flat in the rotation and normal directions.
    for name, result in results.items():
        assert result.solver == name
        assert not result.emergency_stops.any(), name
        np.testing.assert_allclose(
            result.safe_actions, reference.safe_actions, atol=1e-3, err_msg=name
        )


def test_status_port_reports_barriers_and_emergency_stops():
    cbf_filter = CbfQpFilter()
    context = cbf_filter.CreateDefaultContext()
    box = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    cbf_filter.GetInputPort("nominal_action").FixValue(context, [1.0, 0, 0, 0, 0, 0, -1])
    cbf_filter.GetInputPort("X_WE").FixValue(context, RigidTransform())
    cbf_filter.GetInputPort("obstacles").FixValue(context, AbstractValue.Make((box,)))
    status = cbf_filter.GetOutputPort("status").Eval(context)
    assert status.obstacle_names == ("box",) and status.active_obstacles == ("box",)
    assert status.barrier_values[0] == pytest.approx(0.15 - 0.05 - 0.05 - 0.005)
    assert cbf_filter.GetOutputPort("safe_action").Eval(context)[0] < 1.0

    cbf_filter.GetInputPort("X_WE").FixValue(context, RigidTransform([np.nan, 0, 0]))
    status = cbf_filter.GetOutputPort("status").Eval(context)
    assert status.emergency_stop and "not finite" in status.reason
    np.testing.assert_array_equal(
        cbf_filter.GetOutputPort("safe_action").Eval(context), [0, 0, 0, 0, 0, 0, -1]
    )


def test_normals_live_in_the_context_and_persist_between_updates():
    # Started along c_R - c_O: the ascent turns it to the best separating normal at once.
    cbf_filter = CbfQpFilter(CbfQpConfig(initial_normal="centre"))
    context = cbf_filter.CreateDefaultContext()
    bar = Obstacle("bar", Ellipsoid(np.zeros(3), np.eye(3), [0.3, 0.03, 0.03]))
    cbf_filter.GetInputPort("nominal_action").FixValue(context, [0, 0, 0, 0, 0, 0, -1])
    cbf_filter.GetInputPort("X_WE").FixValue(context, RigidTransform([0.25, 0.15, 0.0]))
    cbf_filter.GetInputPort("obstacles").FixValue(context, AbstractValue.Make((bar,)))
    h = []
    for _ in range(10):
        h.append(cbf_filter.GetOutputPort("status").Eval(context).barrier_values[0])
        state = cbf_filter.EvalUniquePeriodicDiscreteUpdate(context)
        context.SetDiscreteState(state)
    # The first step already refines the normal to the best separating one; the Context keeps it.
    np.testing.assert_allclose(h, h[0], atol=1e-9)
    stored = context.get_discrete_state(0).value().reshape(-1, 4)
    assert stored[0, 0] > 0 and np.linalg.norm(stored[0, 1:]) == pytest.approx(1.0)
    fresh = cbf_filter.CreateDefaultContext()
    for name in ("nominal_action", "X_WE", "obstacles"):
        cbf_filter.GetInputPort(name).FixValue(fresh, cbf_filter.GetInputPort(name).Eval(context))
    assert cbf_filter.GetOutputPort("status").Eval(fresh).barrier_values[0] == pytest.approx(h[0])


def test_unconnected_obstacle_port_means_no_obstacles():
    builder = DiagramBuilder()
    cbf_filter = builder.AddSystem(CbfQpFilter())
    nominal = builder.AddSystem(ConstantVectorSource([0.3, 0, 0, 0, 0, 0, 1]))
    pose = builder.AddSystem(ConstantValueSource(AbstractValue.Make(RigidTransform())))
    builder.Connect(nominal.get_output_port(), cbf_filter.GetInputPort("nominal_action"))
    builder.Connect(pose.get_output_port(), cbf_filter.GetInputPort("X_WE"))
    diagram = builder.Build()
    filter_context = cbf_filter.GetMyContextFromRoot(diagram.CreateDefaultContext())
    np.testing.assert_array_equal(
        cbf_filter.GetOutputPort("safe_action").Eval(filter_context), [0.3, 0, 0, 0, 0, 0, 1]
    )


def test_demo_diagram_has_the_documented_ports():
    diagram = MakeFilterDemoDiagram(dataclasses.replace(SCENARIO, steps=1))
    names = {diagram.get_output_port(i).get_name() for i in range(diagram.num_output_ports())}
    assert names == {"filter_status", "safe_action", "nominal_action", "X_WE"}
    cbf_filter = diagram.GetSubsystemByName("cbf_qp_filter")
    assert [cbf_filter.get_input_port(i).get_name() for i in range(3)] == [
        "nominal_action",
        "X_WE",
        "obstacles",
    ]
