"""Closed loop: a point end effector sent at a goal behind a static obstacle ellipsoid."""

import numpy as np
import pytest
from pydrake.geometry.optimization import Hyperellipsoid

from knows_drake.cbf import CbfQp, CbfQpConfig
from knows_drake.kinematic import random_reach_scene, rollout_goal_reaching

EE_RADIUS = 0.02  # the point mass is a 2 cm sphere
SCENES = 1000
STEPS = 300


def intersects(p_WE, obstacle) -> bool:
    """Drake's own ellipsoid intersection test (an optimisation, independent of the barrier)."""
    e = obstacle.ellipsoid
    if np.linalg.norm(p_WE - e.center) > EE_RADIUS + e.semi_axes.max():
        return False  # bounding spheres apart: cannot intersect
    drake_obstacle = Hyperellipsoid(np.diag(1.0 / e.semi_axes) @ e.rotation.T, e.center)
    return drake_obstacle.IntersectsWith(Hyperellipsoid(np.eye(3) / EE_RADIUS, p_WE))


@pytest.mark.slow
def test_never_intersects_and_mostly_reaches_the_goal():
    qp = CbfQp(CbfQpConfig(ee_semi_axes=[EE_RADIUS] * 3))
    rng = np.random.default_rng(2026)
    collided, reached, stopped, unfiltered_collisions = [], 0, 0, 0
    for index in range(SCENES):
        scene = random_reach_scene(rng)
        rollout = rollout_goal_reaching(
            qp, p_WE0=scene.p_WE0, p_WG=scene.p_WG, obstacles=[scene.obstacle], steps=STEPS
        )
        assert rollout.positions.shape == (STEPS + 1, 3)
        if any(intersects(p, scene.obstacle) for p in rollout.positions):
            collided.append(index)
        reached += np.linalg.norm(rollout.positions[-1] - scene.p_WG) < 0.01
        stopped += rollout.emergency_stops > 0
        if index < 50:  # the scenes are hard: unfiltered, the straight line hits the obstacle
            bare = rollout_goal_reaching(
                None, p_WE0=scene.p_WE0, p_WG=scene.p_WG, obstacles=[], steps=STEPS
            )
            unfiltered_collisions += any(intersects(p, scene.obstacle) for p in bare.positions)
    print(
        f"\n{SCENES} scenes x {STEPS} steps: {len(collided)} intersecting, "
        f"{reached} reached the goal ({reached / SCENES:.1%}), {stopped} with emergency stops; "
        f"unfiltered: {unfiltered_collisions}/50 intersect"
    )
    assert collided == []
    assert reached >= 0.95 * SCENES
    assert unfiltered_collisions == 50
