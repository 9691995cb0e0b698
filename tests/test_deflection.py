"""Invisible obstacles that deflect the scripted expert while it is recorded."""

import numpy as np
import pytest

from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.cbf import Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.policies.deflection import (
    InvisibleObstacleConfig,
    InvisibleObstacleFilter,
    sample_invisible_obstacle,
)

CONFIG = libero_filter_config()
P_WE_START = np.array([-0.15, 0.0, 0.25])
R_WE_DOWN = np.diag([1.0, -1.0, -1.0])  # gripper pointing down
TARGET = Ellipsoid(np.array([-0.12, -0.24, 0.03]), np.eye(3), np.array([0.03, 0.04, 0.03]))
BASKET = Ellipsoid(np.array([0.05, 0.28, 0.04]), np.eye(3), np.array([0.1, 0.08, 0.04]))


def start_barrier(obstacle):
    return InvisibleObstacleFilter(obstacle, CONFIG).barrier(P_WE_START, R_WE_DOWN)


def draw(seed, **config):
    return sample_invisible_obstacle(
        np.random.default_rng(seed),
        p_WE_start=P_WE_START,
        target=TARGET,
        destination=BASKET,
        table_z=0.0,
        start_barrier=start_barrier,
        config=InvisibleObstacleConfig(**config),
    )


def test_obstacles_keep_clear_of_the_object_the_destination_and_the_gripper():
    obstacles = [draw(seed) for seed in range(40)]
    assert all(obstacle is not None for obstacle in obstacles)
    clearance = InvisibleObstacleConfig().clearance
    for obstacle in obstacles:
        e = obstacle.ellipsoid
        for other in (TARGET, BASKET):
            gap = np.linalg.norm(e.center[:2] - other.center[:2])
            assert gap >= e.semi_axes[:2].max() + other.semi_axes.max() + clearance - 1e-9
        assert start_barrier(obstacle) >= InvisibleObstacleConfig().min_start_barrier
        assert e.center[2] >= e.semi_axes[2] - 1e-9 or e.center[2] >= 0.14  # on or above table

    # Both placements occur: some on the way to the object, most on the way to the basket.
    def distance_to_line(point, a, b):
        d = (b - a) / np.linalg.norm(b - a)
        offset = point - a
        return abs(offset[0] * d[1] - offset[1] * d[0])

    toward_basket = [
        distance_to_line(o.ellipsoid.center[:2], TARGET.center[:2], BASKET.center[:2])
        < distance_to_line(o.ellipsoid.center[:2], P_WE_START[:2], TARGET.center[:2])
        for o in obstacles
    ]
    assert len(obstacles) / 2 < sum(toward_basket) < len(obstacles)
    raised = [o.ellipsoid.center[2] > o.ellipsoid.semi_axes[2] + 1e-6 for o in obstacles]
    assert 0 < sum(raised) < len(obstacles)


def test_draws_are_seeded_and_none_when_nothing_keeps_clear():
    a, b = draw(3), draw(3)
    np.testing.assert_array_equal(a.ellipsoid.center, b.ellipsoid.center)
    assert not np.array_equal(a.ellipsoid.center, draw(4).ellipsoid.center)
    assert draw(0, clearance=1.0) is None  # no room between object and basket


def test_the_filter_deflects_an_action_into_the_obstacle_and_passes_others():
    obstacle = Obstacle(
        "invisible_obstacle",
        Ellipsoid(np.array([-0.15, -0.25, 0.15]), np.eye(3), np.array([0.04, 0.04, 0.15])),
    )
    deflect = InvisibleObstacleFilter(obstacle, CONFIG)
    p_WE = P_WE_START.copy()
    toward = np.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0])  # straight at it, 5 cm a step
    for _ in range(8):
        action = deflect(toward, p_WE, R_WE_DOWN)
        p_WE = p_WE + CONFIG.max_translation * np.asarray(action[:3])
        assert deflect.barrier(p_WE, R_WE_DOWN) >= 0.0
    assert deflect.deflected_steps > 0 and deflect.emergency_stops == 0
    away = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(deflect(away, p_WE, R_WE_DOWN), away)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_recording_with_an_invisible_obstacle_is_deflected_but_keeps_the_experts_labels():
    from knows_drake.policies.demos import (
        demo_tasks,
        invisible_obstacle_filter,
        record_episode,
        reset_task_scene,
        task_scene,
    )
    from knows_drake.policies.scripted_expert import derive_plan
    from knows_drake.sim.libero_setup import task_bddl_file

    suite, name, instruction = demo_tasks()[0]

    def episode(invisible):
        _, frames = record_episode(suite, name, instruction, 0, 32, 12, "sampled", 0.0, invisible)
        return np.array([f["observation.state"] for f in frames]), [f["action"] for f in frames]

    clean_states, clean_actions = episode(False)
    states, actions = episode(True)
    np.testing.assert_array_equal(states[0], clean_states[0])
    np.testing.assert_array_equal(actions[0], clean_actions[0])  # the expert's own action
    assert np.abs(states[-1, :3] - clean_states[-1, :3]).max() > 0.003  # deflected [m]
    np.testing.assert_array_equal(episode(True)[0], states)  # the obstacle is seeded

    scene, init_states = task_scene(suite, name, 32)
    reset_task_scene(scene, init_states, 0, "sampled")
    deflect = invisible_obstacle_filter(scene, derive_plan(task_bddl_file(suite, name)), 0)
    assert deflect is not None
    assert "invisible_obstacle" not in scene.movable_object_names  # never in the scene
