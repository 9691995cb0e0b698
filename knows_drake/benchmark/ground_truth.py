"""Privileged (simulator ground-truth) obstacle ellipsoids, for the Naive baseline and for
checking perception against the truth."""

import numpy as np

from knows_drake.cbf import CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid

# The Panda gripper of LIBERO's robot (hand and both fingers), in the end-effector frame E that
# the OSC controller tracks (grip site between the fingertips, +z out of the gripper): the
# minimum-volume ellipsoid of its collision geometry, measured on the spatial scene, rounded up
# by a few mm (tests/test_ground_truth.py checks that it encloses the real geometry).
PANDA_GRIPPER_SEMI_AXES = (0.135, 0.037, 0.092)  # along E's x, y, z
PANDA_GRIPPER_CENTER_E = (-0.008, 0.0, -0.070)  # p_EC


def libero_filter_config(**changes) -> CbfQpConfig:
    """The filter configured for LIBERO's Panda gripper (its calibrated ellipsoid)."""
    return CbfQpConfig(
        ee_semi_axes=list(PANDA_GRIPPER_SEMI_AXES), p_EC=list(PANDA_GRIPPER_CENTER_E), **changes
    )


def ground_truth_ellipsoid(scene, name: str) -> Ellipsoid:
    """The minimum-volume ellipsoid of an object's collision geometry, now."""
    points = scene.geometry_points(name)
    if len(points) == 0:
        raise ValueError(f"object {name!r} has no geometry to fit")
    return fit_enclosing_ellipsoid(points)


def ground_truth_obstacle(scene, name: str) -> Obstacle:
    return Obstacle(name, ground_truth_ellipsoid(scene, name), np.zeros(3))
