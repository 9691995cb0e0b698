"""Minimum-volume enclosing ellipsoids of point sets.

The exact solver (Drake's `Hyperellipsoid.MinimumVolumeCircumscribedEllipsoid`, an SDP) runs on
the convex-hull vertices only: it fails above about 2000 raw points, and on the hull vertices of
5000 points it is exact and takes milliseconds. Flat or tiny sets (a plane
of points, a single point) have no full-dimensional hull; they get Drake's lower-dimensional
`AffineBall` fit, padded to a minimum thickness, so the result is never a zero-size ellipsoid.
"""

import logging

import numpy as np

from knows_drake.geometry.ellipsoid import Ellipsoid

logger = logging.getLogger(__name__)

DEFAULT_MIN_SEMI_AXIS = 0.005  # m: no obstacle is thinner than 1 cm for the filter


def fit_enclosing_ellipsoid(points, *, min_semi_axis: float = DEFAULT_MIN_SEMI_AXIS) -> Ellipsoid:
    """The minimum-volume ellipsoid enclosing `points` (N, 3), each semi-axis at least
    `min_semi_axis`.

    Raises:
        ValueError: no points, a wrong shape, or non-finite points.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ValueError("cannot fit an ellipsoid to an empty point set")
    if not np.all(np.isfinite(points)):
        raise ValueError("points must be finite")
    if min_semi_axis <= 0:
        raise ValueError("min_semi_axis must be positive")

    if len(points) == 1 or np.ptp(points, axis=0).max() < 1e-9:
        return Ellipsoid.sphere(points.mean(axis=0), min_semi_axis)
    vertices = _hull_vertices(points)
    if vertices is not None:
        try:
            # lazy: Drake's optimization module (~0.2 s) stays out of importing geometry
            from pydrake.geometry.optimization import Hyperellipsoid

            fit = Hyperellipsoid.MinimumVolumeCircumscribedEllipsoid(vertices.T)
            A = fit.A()
            return _padded(fit.center(), np.linalg.inv(A.T @ A), min_semi_axis)
        except RuntimeError as error:  # solver trouble: fall back to the affine-ball fit
            logger.info("exact ellipsoid fit failed (%s); using the affine-ball fit", error)
    return _affine_ball_fit(points if vertices is None else vertices, min_semi_axis)


def _hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """The convex hull's vertices, or None if the points span less than three dimensions."""
    from scipy.spatial import ConvexHull, QhullError  # lazy: scipy.spatial takes ~0.6 s

    centered = points - points.mean(axis=0)
    singular_values = np.linalg.svd(centered, compute_uv=False)
    if len(points) < 4 or singular_values[2] < 1e-6 * singular_values[0]:
        return None
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return None


def _affine_ball_fit(points: np.ndarray, min_semi_axis: float) -> Ellipsoid:
    # lazy: Drake's optimization module (~0.2 s) stays out of importing geometry
    from pydrake.geometry.optimization import AffineBall

    try:
        ball = AffineBall.MinimumVolumeCircumscribedEllipsoid(points.T)
        B = ball.B()
        return _padded(ball.center(), B @ B.T, min_semi_axis)
    except RuntimeError as error:
        logger.info("affine-ball fit failed (%s); using a principal-axes box fit", error)
        return _principal_box_fit(points, min_semi_axis)


def _principal_box_fit(points: np.ndarray, min_semi_axis: float) -> Ellipsoid:
    """The ellipsoid through the corners of the principal-axes bounding box (encloses it)."""
    center = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - center, full_matrices=True)
    local = (points - center) @ Vt.T
    low, high = local.min(axis=0), local.max(axis=0)
    box_center = center + Vt.T @ ((low + high) / 2)
    half = np.maximum((high - low) / 2 * np.sqrt(3.0), min_semi_axis)
    rotation = Vt.T if np.linalg.det(Vt) > 0 else Vt.T * [1, 1, -1]
    return Ellipsoid(box_center, rotation, half)


def _padded(center, shape_matrix, min_semi_axis) -> Ellipsoid:
    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (shape_matrix + shape_matrix.T))
    semi_axes = np.maximum(np.sqrt(np.maximum(eigenvalues, 0.0)), min_semi_axis)
    if np.linalg.det(eigenvectors) < 0:
        eigenvectors[:, 0] *= -1.0
    return Ellipsoid(np.asarray(center, dtype=float), eigenvectors, semi_axes)
