import numpy as np

from knows_drake.benchmark.ground_truth import (
    PANDA_GRIPPER_CENTER_E,
    PANDA_GRIPPER_SEMI_AXES,
    ground_truth_obstacle,
)
from knows_drake.cbf import Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.systems.obstacle_sources import ObstacleSnapshot


def gripper_ellipsoid(scene) -> Ellipsoid:
    X_WE = scene.X_WE()
    return Ellipsoid(
        X_WE.translation + X_WE.rotation @ PANDA_GRIPPER_CENTER_E,
        X_WE.rotation,
        PANDA_GRIPPER_SEMI_AXES,
    )


def test_calibrated_gripper_ellipsoid_encloses_the_gripper(spatial_scene):
    for command in (-1.0, 1.0):  # open, then closed
        for _ in range(8):
            spatial_scene.step([0, 0, 0.3, 0, 0, 0.2, command])
        points = spatial_scene.geometry_points("gripper")
        assert len(points) > 50
        assert gripper_ellipsoid(spatial_scene).contains(points).all()


def test_ground_truth_obstacle_encloses_its_object(spatial_scene):
    obstacle = ground_truth_obstacle(spatial_scene, "akita_black_bowl_1")
    points = spatial_scene.geometry_points("akita_black_bowl_1")
    scaled = obstacle.ellipsoid.center + (points - obstacle.ellipsoid.center) * (1 - 1e-4)
    assert obstacle.ellipsoid.contains(scaled).all()
    np.testing.assert_allclose(
        obstacle.ellipsoid.center[:2],
        spatial_scene.object_pose("akita_black_bowl_1").translation[:2],
        atol=0.02,
    )
    assert 0.03 < obstacle.ellipsoid.semi_axes.max() < 0.12  # a bowl, not the table


def test_snapshot_is_per_context():
    snapshot = ObstacleSnapshot()
    first, second = snapshot.CreateDefaultContext(), snapshot.CreateDefaultContext()
    mug = Obstacle("mug", Ellipsoid.sphere([0.1, 0, 0], 0.04))
    snapshot.SetObstacles(first, [mug])
    assert snapshot.GetOutputPort("obstacles").Eval(first) == (mug,)
    assert snapshot.GetOutputPort("obstacles").Eval(second) == ()
