"""A scripted collision (the gripper driven into the active obstacle) trips both rules."""

import numpy as np
import pytest

from knows_drake.benchmark.metrics import CollisionMonitor
from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene


@pytest.mark.slow
def test_gripper_driven_into_the_obstacle_is_a_collision_by_both_rules():
    scenario = episode_scenarios("spatial", 0, "II", episodes=[0])[0]
    scene = make_scene(scenario, image_size=64, cameras=())
    try:
        reset_scene(scene, scenario)
        obstacle = scenario.active_obstacle
        names = tuple(n for n in (obstacle, scenario.pedestal) if n)
        monitor = CollisionMonitor(names, obstacle, scene.object_pose(obstacle).translation.copy())
        # Idle for a few steps: no collision by either rule.
        for step in range(1, 6):
            scene.step([0, 0, 0, 0, 0, 0, -1])
            monitor.update(
                step,
                scene.object_pose(obstacle).translation,
                [c.object_name for c in scene.contacts()],
            )
        assert monitor.first_displacement_step is None and monitor.first_contact_step is None
        # Then straight at the obstacle's centre (proportional, saturated): it gets hit.
        for step in range(6, 120):
            p_WO = scene.object_pose(obstacle).translation
            delta = (p_WO + [0, 0, 0.02] - scene.X_WE().translation) / 0.05
            scene.step([*np.clip(delta, -1, 1), 0, 0, 0, -1])
            contacts = scene.contacts()
            monitor.update(
                step,
                scene.object_pose(obstacle).translation,
                [c.object_name for c in contacts],
                [c.robot_geom for c in contacts],
            )
            if monitor.first_displacement_step and monitor.first_contact_step:
                break
        assert monitor.first_contact_step is not None
        assert monitor.first_displacement_step is not None
        assert abs(monitor.first_displacement_step - monitor.first_contact_step) <= 3
        assert monitor.first_contact_robot_geom.startswith("gripper0_")  # the hand, not the arm
    finally:
        scene.close()
