"""The recovery step: a certificate that holds for the barrier realised, not only the predicted one.

The closed loop here moves the end effector by each filtered action and then, as a lagging
controller or a drifting obstacle estimate would, a further `shortfall` towards the obstacle
along the step's separating normal, which lowers the barrier by that much. Intersections are
judged by the independent oracle (tests/ellipsoid_oracle.py).
"""

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import apply_delta_action, goal_reaching_action, random_rotation

from .ellipsoid_oracle import intersects
from .strategies import seeds

SHORTFALL = 0.003  # [m] per step, below the configs' 5 mm safety margin


def run_with_shortfall(qp, p_WE, R_WE, obstacle, goal, steps, shortfall):
    """Steps towards `goal` through the filter, each realised `shortfall(step)` short along the
    normal the filter separated with; the steps after which the oracle finds an intersection,
    and the results."""
    normals, hits, results = {}, [], []
    for step in range(steps):
        result = qp.filter(goal_reaching_action(p_WE, goal), p_WE, R_WE, [obstacle], normals)
        normals = result.normals
        results.append(result)
        p_WE, R_WE = apply_delta_action(p_WE, R_WE, result.action, qp.config.scaling)
        n = result.status.planes.normals[0]  # from the obstacle towards the end effector
        p_WE = p_WE - shortfall(step) * n
        if intersects(qp.end_effector_ellipsoid(p_WE, R_WE), obstacle.ellipsoid):
            hits.append(step)
    return hits, results


def head_on(config):
    """A sphere of 0.1 m at the origin and the end effector 0.3 m away, sent through it."""
    obstacle = Obstacle("o", Ellipsoid(np.zeros(3), np.eye(3), [0.1, 0.1, 0.1]))
    return CbfQp(config), np.array([0.3, 0.0, 0.0]), np.eye(3), obstacle, np.array([-0.3, 0, 0])


def test_without_a_recovery_step_shortfalls_add_up_to_an_intersection():
    # What the recovery step is for: every step is certified, yet the realised barrier sinks.
    qp, p_WE, R_WE, obstacle, goal = head_on(CbfQpConfig())
    hits, results = run_with_shortfall(qp, p_WE, R_WE, obstacle, goal, 60, lambda _: SHORTFALL)
    assert not any(r.status.emergency_stop for r in results)
    assert hits, "a 3 mm shortfall per step never reached the obstacle without recovery"


def test_with_a_recovery_step_the_same_shortfalls_never_reach_the_obstacle():
    qp, p_WE, R_WE, obstacle, goal = head_on(CbfQpConfig(recovery_step=SHORTFALL))
    hits, results = run_with_shortfall(qp, p_WE, R_WE, obstacle, goal, 60, lambda _: SHORTFALL)
    assert hits == []
    assert not any(r.status.emergency_stop for r in results)
    # It holds within the margin: H >= -recovery_step, so h >= margin - recovery_step (2 mm),
    # up to the tolerance of the normals' ascent.
    assert min(min(r.status.barrier_values) for r in results) >= -SHORTFALL - 1e-4
    assert {r.status.certificate for r in results[-20:]} <= {"qp", "held_rotation"}


@settings(max_examples=25, deadline=None)
@given(seed=seeds, gripper=st.booleans(), flat=st.booleans())
def test_shortfalls_up_to_the_recovery_step_never_reach_elongated_or_flat_obstacles(
    seed, gripper, flat
):
    rng = np.random.default_rng(seed)
    config = libero_filter_config() if gripper else CbfQpConfig()
    qp = CbfQp(dataclasses.replace(config, recovery_step=SHORTFALL))
    if flat:
        semi_axes = [rng.uniform(1e-3, 5e-3), rng.uniform(0.1, 0.5), rng.uniform(0.1, 0.5)]
    else:
        semi_axes = [rng.uniform(0.01, 0.03), rng.uniform(0.01, 0.03), rng.uniform(0.2, 0.6)]
    obstacle = Obstacle("o", Ellipsoid(np.zeros(3), random_rotation(rng), semi_axes))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    p_WE0, goal = -direction * rng.uniform(0.3, 0.45), direction * rng.uniform(0.15, 0.3)
    R_WE0 = random_rotation(rng)
    assume(not intersects(qp.end_effector_ellipsoid(p_WE0, R_WE0), obstacle.ellipsoid))
    shortfalls = rng.uniform(0.0, SHORTFALL, 60)
    hits, results = run_with_shortfall(
        qp, p_WE0, R_WE0, obstacle, goal, 60, lambda step: shortfalls[step]
    )
    assert hits == []
    assert not any(r.status.emergency_stop for r in results)


def test_squeezed_inside_the_margin_a_step_that_does_not_deepen_is_taken_not_a_stop():
    # Two walls 2 mm from either side of a 0.05 m sphere: no step gains 3 mm from both.
    walls = [
        Obstacle(name, Ellipsoid(np.array([x, 0.0, 0.0]), np.eye(3), [0.1, 0.5, 0.5]))
        for name, x in (("left", -0.152), ("right", 0.152))
    ]
    config = CbfQpConfig(ee_semi_axes=[0.05, 0.05, 0.05], recovery_step=SHORTFALL)
    qp = CbfQp(config)
    nominal = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
    result = qp.filter(nominal, np.zeros(3), np.eye(3), walls, {})
    status = result.status
    assert not status.emergency_stop
    assert status.certificate == "no_recovery"
    assert "no step recovers" in "; ".join(status.solver_failures)
    assert min(status.predicted_barrier_values) >= min(status.barrier_values) - 1e-9


@pytest.mark.parametrize("value", [-1e-3, 0.05, float("nan")])
def test_a_recovery_step_outside_the_action_box_is_refused(value):
    with pytest.raises(ValueError, match="recovery_step"):
        CbfQpConfig(recovery_step=value)
