"""Hypothesis strategies shared by the CBF tests."""

import numpy as np
from hypothesis import strategies as st

from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import random_rotation

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_ellipsoid(rng, *, center_scale=0.3, min_axis=0.02, max_axis=0.15) -> Ellipsoid:
    return Ellipsoid(
        rng.uniform(-center_scale, center_scale, 3),
        random_rotation(rng),
        rng.uniform(min_axis, max_axis, 3),
    )


def unit(v):
    return np.asarray(v, dtype=float) / np.linalg.norm(v)
