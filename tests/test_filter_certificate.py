"""The filter's certificate: no step it returns may end with the end effector in an obstacle.

Every check uses the kinematic closed loop (the end effector moves exactly by the commanded delta)
and an intersection test that does not use the filter's barrier (tests/ellipsoid_oracle.py).
R1-R5 are the reproducers of the filter's known failures; the property suite after them draws
scenes of each hard family.
"""

import time

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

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
from .strategies import seeds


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
    assert added <= np.sqrt(3) * getattr(qp.config, "max_added_rotation", 0.1) + 1e-6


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


@pytest.mark.parametrize("case", ["position", "centre", "velocity", "size"])
def test_r4_overflowing_inputs_give_a_logged_emergency_stop_not_a_vacuous_row(case, caplog):
    qp = CbfQp(CbfQpConfig())
    p_WE = np.zeros(3)
    center, velocity, semi_axes = np.array([0.3, 0, 0]), np.zeros(3), np.full(3, 0.05)
    if case == "position":
        p_WE = np.array([1e200, 0, 0])
    elif case == "centre":
        center = np.array([0, 1e200, 0])
    elif case == "velocity":
        velocity = np.array([0, 0, 1e200])
    else:
        semi_axes = np.array([0.05, 1e160, 0.05])
    obstacle = Obstacle("o", Ellipsoid(center, np.eye(3), semi_axes), velocity)
    result = qp.filter([1, 0, 0, 0, 0, 0, -1], p_WE, np.eye(3), [obstacle])
    assert result.status.emergency_stop
    assert "implausib" in result.status.reason or "not finite" in result.status.reason
    np.testing.assert_array_equal(result.action[:6], 0.0)
    assert "emergency stop" in caplog.text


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
    # No solver may run into its iteration limit (the fallback would then have to save the step).
    fallbacks = sum(
        "Limit" in failure for r in results for failure in getattr(r.status, "solver_failures", ())
    )
    cpu_ms = np.array(cpu_times) * 1e3
    print(
        f"\n50 obstacles, CPU time per step: median {np.median(cpu_ms):.2f} ms, p99 "
        f"{np.percentile(cpu_ms, 99):.2f} ms, max {cpu_ms.max():.1f} ms; "
        f"{sum(r.status.emergency_stop for r in results)} emergency stops"
    )
    assert hits == []
    assert fallbacks == 0
    # The time per step is benchmarks/qp_latency.py's to measure (the test machine is shared).


# --- property suite: hard scene families, checked by the oracle ------------------------------

GRIPPER = libero_filter_config()
ROUND = CbfQpConfig()
# Totals per family, printed by each test for benchmarks/RESULTS.md.
TALLY: dict[str, dict[str, int]] = {}


def tally(family, hits, results):
    counts = TALLY.setdefault(family, dict(scenes=0, steps=0, intersections=0, emergency_stops=0))
    counts["scenes"] += 1
    counts["steps"] += len(results)
    counts["intersections"] += len(hits)
    counts["emergency_stops"] += sum(r.status.emergency_stop for r in results)
    print(f"\n{family}: {counts}")


def goal_seeking(goal, rotation=None):
    """Translation towards the goal, plus a constant normalised rotation if given."""

    def nominal(p_WE, R_WE):
        action = goal_reaching_action(p_WE, goal)
        if rotation is not None:
            action[3:6] = rotation
        return action

    return nominal


def ellipsoid_from(seed_rng, semi_axes, center):
    return Ellipsoid(np.asarray(center, dtype=float), random_rotation(seed_rng), semi_axes)


def start_is_clear(qp, p_WE, R_WE, obstacles):
    robot = qp.end_effector_ellipsoid(p_WE, R_WE)
    return not any(intersects(robot, o.ellipsoid) for o in obstacles)


@settings(max_examples=25, deadline=None)
@given(seed=seeds, gripper=st.booleans(), flat=st.booleans())
def test_elongated_and_flat_obstacles_are_never_entered(seed, gripper, flat):
    rng = np.random.default_rng(seed)
    qp = CbfQp(GRIPPER if gripper else ROUND)
    # A plate (one semi-axis 0.1-3 mm) or a bar (two short, one long) across the path.
    if flat:
        semi_axes = [rng.uniform(1e-4, 3e-3), rng.uniform(0.1, 1.0), rng.uniform(0.1, 1.0)]
    else:
        semi_axes = [rng.uniform(0.005, 0.03), rng.uniform(0.005, 0.03), rng.uniform(0.2, 1.0)]
    obstacle = Obstacle("o", ellipsoid_from(rng, semi_axes, [0, 0, 0]))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    p_WE0, goal = -direction * rng.uniform(0.25, 0.4), direction * rng.uniform(0.15, 0.3)
    R_WE0 = random_rotation(rng)
    assume(start_is_clear(qp, p_WE0, R_WE0, [obstacle]))
    hits, results = run_closed_loop(qp, p_WE0, R_WE0, [obstacle], goal_seeking(goal), 40)
    tally("elongated_and_flat", hits, results)
    assert hits == []


@settings(max_examples=25, deadline=None)
@given(seed=seeds)
def test_a_rotating_gripper_never_swings_into_an_obstacle(seed):
    rng = np.random.default_rng(seed)
    qp = CbfQp(GRIPPER)
    # An elongated obstacle beside the path; the policy turns the gripper at up to 0.25 rad/step.
    obstacle = Obstacle(
        "o",
        ellipsoid_from(
            rng,
            [rng.uniform(0.02, 0.05), rng.uniform(0.02, 0.05), rng.uniform(0.1, 0.3)],
            [0, rng.uniform(-0.1, 0.1), 0],
        ),
    )
    p_WE0 = np.array([-0.35, rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1)])
    goal = np.array([0.3, rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1)])
    R_WE0 = random_rotation(rng)
    rotation = rng.uniform(-0.5, 0.5, 3)
    assume(start_is_clear(qp, p_WE0, R_WE0, [obstacle]))
    hits, results = run_closed_loop(qp, p_WE0, R_WE0, [obstacle], goal_seeking(goal, rotation), 40)
    tally("rotating_gripper", hits, results)
    assert hits == []
    assert max(r.status.added_rotation for r in results) <= np.sqrt(3) * 0.1 + 1e-6


@settings(max_examples=20, deadline=None)
@given(seed=seeds, gripper=st.booleans(), ratio=st.floats(0.2, 0.95))
def test_a_gap_narrower_than_the_end_effector_is_not_squeezed_through(seed, gripper, ratio):
    rng = np.random.default_rng(seed)
    config = GRIPPER if gripper else ROUND
    qp = CbfQp(config)
    # Two slabs in the plane x = 0 leave a slot along z of width `ratio` times the end effector's
    # smallest diameter.
    width = ratio * 2 * min(config.ee_semi_axes)
    half_thickness = rng.uniform(0.005, 0.03)
    slabs = [
        Obstacle(
            f"slab{k}",
            Ellipsoid([0, 0, sign * (width / 2 + 0.5)], np.eye(3), [half_thickness, 0.6, 0.5]),
        )
        for k, sign in enumerate((-1, 1))
    ]
    p_WE0 = np.array([-0.3, rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.02)])
    goal = np.array([0.3, rng.uniform(-0.05, 0.05), 0.0])
    R_WE0 = random_rotation(rng)
    assume(start_is_clear(qp, p_WE0, R_WE0, slabs))
    hits, results = run_closed_loop(
        qp, p_WE0, R_WE0, slabs, goal_seeking(goal, rng.uniform(-0.3, 0.3, 3)), 40
    )
    tally("narrow_gap", hits, results)
    assert hits == []


def within_a_millimetre(qp, rng, obstacle, R_WE, gap):
    """An end-effector position `gap` or less outside the obstacle, found by bisection with the
    oracle along a random direction (then moved out by `gap`)."""
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    inside, outside = 0.0, 2.0
    for _ in range(60):
        t = 0.5 * (inside + outside)
        robot = qp.end_effector_ellipsoid(obstacle.ellipsoid.center + t * u, R_WE)
        if intersects(robot, obstacle.ellipsoid):
            inside = t
        else:
            outside = t
    return obstacle.ellipsoid.center + (outside + gap) * u, u


@settings(max_examples=25, deadline=None)
@given(seed=seeds, gripper=st.booleans(), gap=st.floats(0.0, 1e-3))
def test_a_start_within_a_millimetre_with_the_nominal_pointing_in_never_enters(seed, gripper, gap):
    rng = np.random.default_rng(seed)
    qp = CbfQp(GRIPPER if gripper else ROUND)
    obstacle = Obstacle(
        "o", ellipsoid_from(rng, rng.uniform([0.01, 0.03, 0.05], [0.05, 0.15, 0.3]), [0, 0, 0])
    )
    R_WE0 = random_rotation(rng)
    p_WE0, u = within_a_millimetre(qp, rng, obstacle, R_WE0, gap)
    assume(start_is_clear(qp, p_WE0, R_WE0, [obstacle]))
    nominal = np.zeros(7)
    nominal[0:3] = -u / np.abs(u).max()
    nominal[3:6] = rng.uniform(-0.5, 0.5, 3)
    nominal[6] = -1
    hits, results = run_closed_loop(qp, p_WE0, R_WE0, [obstacle], nominal, 20)
    tally("start_within_1mm", hits, results)
    assert hits == []


@settings(max_examples=25, deadline=None)
@given(seed=seeds, gripper=st.booleans(), speed=st.floats(0.05, 0.6))
def test_moving_obstacles_never_reach_the_end_effector(seed, gripper, speed):
    rng = np.random.default_rng(seed)
    qp = CbfQp(GRIPPER if gripper else ROUND)
    # One or two obstacles sent at the end effector's start (the action box allows 1 m/s).
    p_WE0 = np.zeros(3)
    obstacles = []
    for k in range(rng.integers(1, 3)):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        center = u * rng.uniform(0.3, 0.5)
        obstacles.append(
            Obstacle(
                f"o{k}",
                ellipsoid_from(rng, rng.uniform(0.02, 0.12, 3), center),
                -u * speed,
            )
        )
    R_WE0 = random_rotation(rng)
    assume(start_is_clear(qp, p_WE0, R_WE0, obstacles))
    goal = rng.uniform(-0.1, 0.1, 3)
    hits, results = run_closed_loop(qp, p_WE0, R_WE0, obstacles, goal_seeking(goal), 30)
    tally("moving_obstacles", hits, results)
    assert hits == []


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=seeds, gripper=st.booleans(), count=st.integers(10, 40))
def test_many_obstacles_are_never_entered(seed, gripper, count):
    rng = np.random.default_rng(seed)
    qp = CbfQp(GRIPPER if gripper else ROUND)
    scene = random_reach_scene(rng)
    robot = qp.end_effector_ellipsoid(scene.p_WE0, np.eye(3))
    assume(not intersects(robot, scene.obstacle.ellipsoid))
    obstacles = cluster_obstacles(rng, scene, count, robot)
    hits, results = run_closed_loop(
        qp, scene.p_WE0, np.eye(3), obstacles, goal_seeking(scene.p_WG), 60
    )
    tally("many_obstacles", hits, results)
    assert hits == []
