"""Privileged (simulator ground-truth) obstacle ellipsoids, for the Naive baseline and for
checking perception against the truth."""

import numpy as np

from knows_drake.cbf import CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid
from knows_drake.sim.panda import PANDA_GRIPPER_CENTER_E, PANDA_GRIPPER_SEMI_AXES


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
