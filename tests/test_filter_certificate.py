"""The filter's certificate: no step it returns may end with the end effector in an obstacle.

Every check uses the kinematic closed loop (the end effector moves exactly by the commanded delta)
and an intersection test that does not use the filter's barrier (tests/ellipsoid_oracle.py).
R1-R5 are the reproducers of the filter's known failures; the property suite after them draws
scenes of each hard family.
"""

import time

import numpy as np
import pytest

from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import (
    apply_delta_action,
    goal_reaching_action,
    random_reach_scene,
    random_rotation,
)

from .ellipsoid_oracle import intersects


def run_closed_loop(qp, p_WE, R_WE, obstacles, nominal, steps, normals=None, cpu_times=None):
    """Filters `nominal` (an action, or a function of (p_WE, R_WE)) for `steps` steps, moving the
    end effector exactly by each filtered action and each obstacle by its velocity. Returns the
    indices of the steps after which the oracle finds an intersection, and the results. The
    filter's CPU time per step is appended to `cpu_times`."""
    cpu_times = [] if cpu_times is None else cpu_times
    normals = dict(normals or {})
    p_WE, R_WE = np.asarray(p_WE, dtype=float), np.asarray(R_WE, dtype=float)
    dt = qp.config.time_step
    hits, results = [], []
    for step in range(steps):
        action = nominal(p_WE, R_WE) if callable(nominal) else nominal
        start = time.thread_time()
        result = qp.filter(action, p_WE, R_WE, obstacles, normals)
        cpu_times.append(time.thread_time() - start)
        normals = result.normals
        results.append(result)
        p_WE, R_WE = apply_delta_action(p_WE, R_WE, result.action, qp.config.scaling)
        obstacles = [
            Obstacle(o.name, o.ellipsoid.translated(o.velocity * dt), o.velocity) for o in obstacles
        ]
        robot = qp.end_effector_ellipsoid(p_WE, R_WE)
        if any(intersects(robot, o.ellipsoid) for o in obstacles):
            hits.append(step)
    return hits, results


# --- R1-R5 ---------------------------------------------------------------------------------


def test_r1_thin_plate_is_not_crossed():
    qp = CbfQp(CbfQpConfig())
    plate = Obstacle("plate", Ellipsoid([0.15, 0.0, 0.0], np.eye(3), [0.03, 0.4, 0.4]))
    hits, results = run_closed_loop(
        qp, np.zeros(3), np.eye(3), [plate], np.array([1, 0.3, 0, 0, 0, 0, -1.0]), 30
    )
    assert hits == []
    assert all(r.status.min_barrier >= -1e-9 for r in results if not r.status.emergency_stop)


def test_r2_large_wall_is_not_crossed():
    qp = CbfQp(CbfQpConfig())
    wall = Obstacle("wall", Ellipsoid([0.15, 0.0, 0.0], np.eye(3), [0.02, 10.0, 10.0]))
    hits, results = run_closed_loop(
        qp, np.zeros(3), np.eye(3), [wall], np.array([1, 0.3, 0, 0, 0, 0, -1.0]), 30
    )
    assert hits == []
    # Every step that moves towards the wall is certified by a positive barrier.
    for r in results:
        assert r.status.emergency_stop or r.status.min_barrier >= -1e-9


def test_r3_one_step_of_the_gripper_past_a_sphere_does_not_intersect():
    qp = CbfQp(libero_filter_config())
    p_WE, R_WE = np.array([0.0, 0.0, 0.3]), np.diag([1.0, -1.0, -1.0])
    sphere = Obstacle("sphere", Ellipsoid.sphere([-0.091, 0.09, 0.37], 0.05))
    assert not intersects(qp.end_effector_ellipsoid(p_WE, R_WE), sphere.ellipsoid)
    nominal = np.array([-1, 0.99, 0.77, 0, 0, 0, -1.0])
    result = qp.filter(nominal, p_WE, R_WE, [sphere])
    p_next, R_next = apply_delta_action(p_WE, R_WE, result.action, qp.config.scaling)
    assert not intersects(qp.end_effector_ellipsoid(p_next, R_next), sphere.ellipsoid)
    # No more rotation than the configured bound that the policy did not ask for (it asked
    # for none).
    added = np.linalg.norm(result.action[3:6] * qp.config.max_rotation)
    assert added <= np.sqrt(3) * getattr(qp.config, "max_added_rotation", 0.1) + 1e-9


@pytest.mark.parametrize("corrupt", [[np.inf, 0.0, 0.0], [np.nan, 1.0, 0.0], [0.0, 0.0, 0.0]])
def test_r4_a_corrupt_carried_normal_is_repaired_and_never_handed_back(corrupt):
    qp = CbfQp(CbfQpConfig())
    box = Obstacle("box", Ellipsoid.sphere([0.3, 0.0, 0.0], 0.05))
    normals = {"box": np.array(corrupt)}
    p_WE = np.zeros(3)
    for _ in range(5):
        result = qp.filter([0.5, 0, 0, 0, 0, 0, -1], p_WE, np.eye(3), [box], normals)
        assert not result.status.emergency_stop, result.status.reason
        for normal in result.normals.values():
            assert np.all(np.isfinite(normal)) and np.linalg.norm(normal) == pytest.approx(1.0)
        normals = result.normals
        p_WE, _ = apply_delta_action(p_WE, np.eye(3), result.action)


@pytest.mark.parametrize("scale", [1e300, 1e-300, 1e200])
def test_r4_a_huge_or_tiny_carried_normal_does_not_make_its_row_vacuous(scale):
    qp = CbfQp(CbfQpConfig())
    # 4 cm apart: the unfiltered full step (5 cm) would end inside the sphere.
    box = Obstacle("box", Ellipsoid.sphere([0.14, 0.0, 0.0], 0.05))
    nominal = np.array([1.0, 0, 0, 0, 0, 0, -1])
    p_next, _ = apply_delta_action(np.zeros(3), np.eye(3), nominal)
    assert intersects(qp.end_effector_ellipsoid(p_next, np.eye(3)), box.ellipsoid)
    normals = {"box": np.array([-1.0, 0.0, 0.0]) * scale}
    result = qp.filter(nominal, np.zeros(3), np.eye(3), [box], normals)
    p_next, _ = apply_delta_action(np.zeros(3), np.eye(3), result.action)
    assert not intersects(qp.end_effector_ellipsoid(p_next, np.eye(3)), box.ellipsoid)
    for normal in result.normals.values():
        assert np.all(np.isfinite(normal)) and np.linalg.norm(normal) == pytest.approx(1.0)


def cluster_obstacles(rng, scene, count, robot, spread=0.25, clearance=0.03):
    """The reach scene's obstacle and `count - 1` small ones scattered densely around the path,
    none within `clearance` of the goal or overlapping the end effector's start ellipsoid."""
    obstacles = [scene.obstacle]
    while len(obstacles) < count:
        candidate = Ellipsoid(
            rng.uniform(-spread, spread, 3), random_rotation(rng), rng.uniform(0.02, 0.06, 3)
        )
        if candidate.inflated(clearance).contains(scene.p_WG).any():
            continue
        if not intersects(robot.inflated(0.01), candidate):
            obstacles.append(Obstacle(f"o{len(obstacles)}", candidate))
    return obstacles


@pytest.mark.slow
@pytest.mark.parametrize("config", [CbfQpConfig(), libero_filter_config()], ids=["round", "libero"])
def test_r5_fifty_obstacles_stay_real_time(config):
    qp = CbfQp(config)
    qp.filter(
        np.zeros(7), np.zeros(3), np.eye(3), [Obstacle("o", Ellipsoid.sphere([1, 0, 0], 0.1))]
    )
    rng = np.random.default_rng(1)
    cpu_times, hits, results = [], [], []
    for _ in range(3):
        scene = random_reach_scene(rng)
        robot = qp.end_effector_ellipsoid(scene.p_WE0, np.eye(3))
        if intersects(robot, scene.obstacle.ellipsoid):
            continue
        obstacles = cluster_obstacles(rng, scene, 50, robot)
        step_hits, step_results = run_closed_loop(
            qp,
            scene.p_WE0,
            np.eye(3),
            obstacles,
            lambda p, R, goal=scene.p_WG: goal_reaching_action(p, goal),
            60,
            cpu_times=cpu_times,
        )
        hits += step_hits
        results += step_results
    # The first solver tried for a program of this size must succeed: no iteration limits.
    fallbacks = sum(bool(getattr(r.status, "solver_failures", ())) for r in results)
    cpu_ms = np.array(cpu_times) * 1e3
    print(
        f"\n50 obstacles, CPU time per step: median {np.median(cpu_ms):.2f} ms, p99 "
        f"{np.percentile(cpu_ms, 99):.2f} ms, max {cpu_ms.max():.1f} ms; "
        f"{sum(r.status.emergency_stop for r in results)} emergency stops"
    )
    assert hits == []
    assert fallbacks == 0
    # CPU rather than wall time: the test machine is shared. benchmarks/qp_latency.py measures
    # wall time per step on its own.
    assert np.median(cpu_ms) <= 5.0
    assert np.percentile(cpu_ms, 99) <= 6.0
    assert cpu_ms.max() <= 50.0  # never a control period, not even when 50 obstacles appear
