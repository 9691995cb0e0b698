"""Geometry value types and fits (framework-free)."""

from knows_drake.geometry.ellipsoid import Ellipsoid
from knows_drake.geometry.fitting import fit_enclosing_ellipsoid

__all__ = ["Ellipsoid", "fit_enclosing_ellipsoid"]
