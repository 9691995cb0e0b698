"""Calibration of LIBERO's Panda robot that the filter and perception share.

The gripper (hand and both fingers) in the end-effector frame E that the OSC controller tracks
(grip site between the fingertips, +z out of the gripper): the minimum-volume ellipsoid of its
collision geometry, measured on the spatial scene and rounded up by a few mm
(tests/test_ground_truth.py checks that it encloses the real geometry).

The gripper's parts, each its own ellipsoid in E (knows_drake.sim.robot_body: the hand's two
halves, and a finger's at closed fingers, slid by its joint position along `axis_F`, swept over
one step's travel), from
`calibrate_gripper_parts` on the spatial scene (tests/test_robot_body.py checks them against
the real geometry at several openings).
"""

from knows_drake.sim.robot_body import PartShape

PANDA_GRIPPER_SEMI_AXES = (0.135, 0.037, 0.092)  # along E's x, y, z
PANDA_GRIPPER_CENTER_E = (-0.008, 0.0, -0.070)  # p_EC

PANDA_GRIPPER_PARTS = {
    "hand1": PartShape(
        semi_axes=(0.046, 0.059, 0.08),
        rotation_vector_FC=(1.0998, -1.1049, -1.271),
        p_FC=(-0.0406, 0.0001, -0.0712),
    ),
    "hand2": PartShape(
        semi_axes=(0.042, 0.063, 0.086),
        rotation_vector_FC=(1.3006, -1.2968, -1.147),
        p_FC=(0.041, 0.0001, -0.0755),
    ),
    "finger1": PartShape(
        semi_axes=(0.02, 0.031, 0.047),
        rotation_vector_FC=(-2.0954, -2.0958, 0.2492),
        p_FC=(-0.0116, 0.0, -0.0246),
        axis_F=(-1.0, 0.0, 0.0),
        finger_index=0,
    ),
    "finger2": PartShape(
        semi_axes=(0.02, 0.031, 0.047),
        rotation_vector_FC=(0.1858, -0.1862, -1.5626),
        p_FC=(0.0116, 0.0, -0.0246),
        axis_F=(-1.0, 0.0, 0.0),
        finger_index=1,
    ),
}
