"""The perception LeafSystems that need no scene: TrackedObstacles and EndEffectorShape."""

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from knows_drake.geometry import Ellipsoid
from knows_drake.perception import TrackedObject, TrackStatus, end_effector_shape
from knows_drake.perception.synthetic import look_at
from knows_drake.systems.ellipsoid_tracker import TrackedObstacles
from knows_drake.systems.end_effector_shape import EndEffectorShape

R_WE = look_at([0, 0, 0], [0, 0, -1])  # gripper pointing down
X_WE = RigidTransform(RotationMatrix(R_WE), [0.0, 0.0, 1.0])
BOTTLE = TrackedObject(
    "bottle",
    TrackStatus.TRACKED,
    Ellipsoid(np.array([0.0, 0.0, 0.93]), np.eye(3), np.array([0.03, 0.03, 0.1])),
    np.zeros(3),
)
MUG = TrackedObject("mug", TrackStatus.TRACKED, Ellipsoid.sphere([0.3, 0, 0.9], 0.05), np.zeros(3))
UNSEEN = TrackedObject("far", TrackStatus.NOT_VISIBLE, None, np.zeros(3))


def test_tracked_obstacles_leave_out_the_excluded_labels():
    system = TrackedObstacles()
    context = system.CreateDefaultContext()
    system.GetInputPort("tracked_objects").FixValue(context, (BOTTLE, MUG, UNSEEN))
    names = lambda: [o.name for o in system.GetOutputPort("obstacles").Eval(context)]  # noqa: E731
    assert names() == ["bottle", "mug"]
    system.SetExcluded(context, ["bottle"])
    assert names() == ["mug"]


def test_end_effector_shape_grows_only_while_a_candidate_is_held():
    system = EndEffectorShape(candidates=["bottle"])
    context = system.CreateDefaultContext()
    system.GetInputPort("X_WE").FixValue(context, X_WE)
    system.GetInputPort("tracked_objects").FixValue(context, (BOTTLE, MUG))
    shape = system.GetOutputPort("ee_shape")
    system.GetInputPort("gripper").FixValue(context, [0.04, -0.04])  # open
    np.testing.assert_array_equal(shape.Eval(context), end_effector_shape())
    system.GetInputPort("gripper").FixValue(context, [0.02, -0.02])  # closed on the bottle
    held = shape.Eval(context)
    np.testing.assert_allclose(held, end_effector_shape((0.03, 0.17)))
    assert held[2] > end_effector_shape()[2]
    system.SetCandidates(context, ["mug"])  # the mug is not at the fingers
    np.testing.assert_array_equal(shape.Eval(context), end_effector_shape())


def test_tracked_obstacles_leave_out_the_estimated_target_and_the_held_object():
    system = TrackedObstacles(excluded_input=True, exclude_held=True)
    context = system.CreateDefaultContext()
    system.GetInputPort("tracked_objects").FixValue(context, (BOTTLE, MUG, UNSEEN))
    system.GetInputPort("excluded_labels").FixValue(context, ("mug",))
    system.GetInputPort("X_WE").FixValue(context, X_WE)
    names = lambda: [o.name for o in system.GetOutputPort("obstacles").Eval(context)]  # noqa: E731
    system.GetInputPort("gripper").FixValue(context, [0.04, -0.04])  # open: holds nothing
    assert names() == ["bottle"]
    system.GetInputPort("gripper").FixValue(context, [0.02, -0.02])  # closed on the bottle
    assert names() == []
    system.GetInputPort("excluded_labels").FixValue(context, ())  # the estimator abstains
    assert names() == ["mug"]
