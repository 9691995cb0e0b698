"""Geometry value types (framework-free)."""

from knows_drake.geometry.ellipsoid import Ellipsoid

__all__ = ["Ellipsoid"]
