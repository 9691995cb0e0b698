"""Calibration of LIBERO's Panda robot that the filter and perception share.

The gripper (hand and both fingers) in the end-effector frame E that the OSC controller tracks
(grip site between the fingertips, +z out of the gripper): the minimum-volume ellipsoid of its
collision geometry, measured on the spatial scene and rounded up by a few mm
(tests/test_ground_truth.py checks that it encloses the real geometry).
"""

PANDA_GRIPPER_SEMI_AXES = (0.135, 0.037, 0.092)  # along E's x, y, z
PANDA_GRIPPER_CENTER_E = (-0.008, 0.0, -0.070)  # p_EC
