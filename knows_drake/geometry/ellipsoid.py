"""Ellipsoids as immutable value types.

An ellipsoid E = {p : (p - c)^T Q^{-1} (p - c) <= 1} with Q = R diag(a^2) R^T, stored as its
centre c, the rotation R whose columns are the principal axes, and the semi-axes a.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_ORTHONORMAL_TOLERANCE = 1e-6


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)  # always a private copy
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """An ellipsoid in the world frame W.

    Attributes:
        center: p_WC, shape (3,).
        rotation: R_WC, shape (3, 3); its columns are the principal axes in W.
        semi_axes: shape (3,), strictly positive, in metres.
    """

    center: np.ndarray
    rotation: np.ndarray
    semi_axes: np.ndarray

    def __post_init__(self):
        center = _frozen(self.center)
        rotation = _frozen(self.rotation)
        semi_axes = _frozen(self.semi_axes)
        if center.shape != (3,):
            raise ValueError(f"Ellipsoid center must have shape (3,), got {center.shape}")
        if rotation.shape != (3, 3):
            raise ValueError(f"Ellipsoid rotation must have shape (3, 3), got {rotation.shape}")
        if semi_axes.shape != (3,):
            raise ValueError(f"Ellipsoid semi_axes must have shape (3,), got {semi_axes.shape}")
        if not (np.all(np.isfinite(center)) and np.all(np.isfinite(rotation))):
            raise ValueError("Ellipsoid center and rotation must be finite")
        if not np.all(np.isfinite(semi_axes)) or np.any(semi_axes <= 0.0):
            raise ValueError(f"Ellipsoid semi_axes must be finite and positive, got {semi_axes}")
        orthonormality_error = np.max(np.abs(rotation.T @ rotation - np.eye(3)))
        if orthonormality_error > _ORTHONORMAL_TOLERANCE or np.linalg.det(rotation) < 0:
            raise ValueError(
                f"Ellipsoid rotation must be a proper rotation matrix "
                f"(|R^T R - I| = {orthonormality_error:.2e}, det = {np.linalg.det(rotation):.3f})"
            )
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "semi_axes", semi_axes)
        object.__setattr__(
            self, "_shape_matrix", _frozen(rotation @ np.diag(semi_axes**2) @ rotation.T)
        )

    @classmethod
    def sphere(cls, center, radius: float) -> Ellipsoid:
        return cls(center=center, rotation=np.eye(3), semi_axes=np.full(3, float(radius)))

    @classmethod
    def from_shape_matrix(cls, center, shape_matrix) -> Ellipsoid:
        """Builds the ellipsoid from Q = R diag(a^2) R^T (symmetric positive definite)."""
        shape_matrix = np.asarray(shape_matrix, dtype=float)
        if shape_matrix.shape != (3, 3) or not np.all(np.isfinite(shape_matrix)):
            raise ValueError("shape_matrix must be a finite 3x3 matrix")
        eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (shape_matrix + shape_matrix.T))
        if eigenvalues[0] <= 0.0:
            raise ValueError(f"shape_matrix must be positive definite, eigenvalues {eigenvalues}")
        if np.linalg.det(eigenvectors) < 0:
            eigenvectors[:, 0] *= -1.0
        return cls(center=center, rotation=eigenvectors, semi_axes=np.sqrt(eigenvalues))

    @property
    def shape_matrix(self) -> np.ndarray:
        """Q = R diag(a^2) R^T."""
        return self._shape_matrix

    def support(self, direction) -> float:
        """sqrt(n^T Q n): for a unit n, the distance from the centre to the tangent plane with
        normal n (the support function of the ellipsoid centred at the origin)."""
        n = np.asarray(direction, dtype=float)
        return float(np.sqrt(n @ self._shape_matrix @ n))

    def contains(self, points) -> np.ndarray:
        """Whether each point (shape (3,) or (N, 3)) lies inside or on the ellipsoid."""
        p_CP = np.atleast_2d(np.asarray(points, dtype=float)) - self.center
        local = p_CP @ self.rotation / self.semi_axes
        return np.sum(local**2, axis=1) <= 1.0

    def translated(self, offset) -> Ellipsoid:
        return Ellipsoid(
            self.center + np.asarray(offset, dtype=float), self.rotation, self.semi_axes
        )

    def moved_to(self, center) -> Ellipsoid:
        """The same shape at `center`. Only the centre is checked: the shape was validated once
        (a tracker moves every ellipsoid every step)."""
        center = _frozen(center)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ValueError(f"Ellipsoid center must be a finite 3-vector, got {center}")
        moved = object.__new__(Ellipsoid)
        object.__setattr__(moved, "center", center)
        for name in ("rotation", "semi_axes", "_shape_matrix"):
            object.__setattr__(moved, name, getattr(self, name))
        return moved

    def inflated(self, margin: float) -> Ellipsoid:
        """The ellipsoid with each semi-axis grown by `margin`: it reaches `margin` further along
        its principal axes and slightly less in between (inside the true offset set)."""
        return Ellipsoid(self.center, self.rotation, self.semi_axes + float(margin))

    @property
    def volume(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))

    def __repr__(self) -> str:
        c = np.array2string(self.center, precision=3)
        a = np.array2string(self.semi_axes, precision=3)
        return f"Ellipsoid(center={c}, semi_axes={a})"
