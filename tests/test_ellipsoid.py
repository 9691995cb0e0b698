import numpy as np
import pytest

from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import random_rotation


def test_shape_matrix_and_support(rng):
    R = random_rotation(rng)
    e = Ellipsoid([1.0, 2.0, 3.0], R, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(e.shape_matrix, R @ np.diag([0.01, 0.04, 0.09]) @ R.T)
    # The support along a principal axis is that semi-axis.
    for k, a in enumerate([0.1, 0.2, 0.3]):
        assert e.support(R[:, k]) == pytest.approx(a)
    assert e.contains(e.center + 0.99 * 0.3 * R[:, 2])[0]
    assert not e.contains(e.center + 1.01 * 0.3 * R[:, 2])[0]


def test_from_shape_matrix_round_trip(rng):
    e = Ellipsoid(rng.normal(size=3), random_rotation(rng), [0.05, 0.1, 0.2])
    f = Ellipsoid.from_shape_matrix(e.center, e.shape_matrix)
    np.testing.assert_allclose(f.shape_matrix, e.shape_matrix, atol=1e-12)
    assert np.linalg.det(f.rotation) == pytest.approx(1.0)


def test_is_immutable():
    e = Ellipsoid.sphere([0, 0, 0], 0.1)
    with pytest.raises(ValueError):
        e.center[0] = 1.0
    with pytest.raises(AttributeError):
        e.center = np.ones(3)


@pytest.mark.parametrize(
    "center, rotation, semi_axes, message",
    [
        ([0, 0], np.eye(3), [1, 1, 1], "center"),
        ([0, 0, np.nan], np.eye(3), [1, 1, 1], "finite"),
        ([0, 0, 0], np.eye(3), [1, 0, 1], "positive"),
        ([0, 0, 0], np.eye(3), [1, -1, 1], "positive"),
        ([0, 0, 0], 2 * np.eye(3), [1, 1, 1], "rotation"),
        ([0, 0, 0], -np.eye(3), [1, 1, 1], "rotation"),
    ],
)
def test_rejects_bad_input(center, rotation, semi_axes, message):
    with pytest.raises(ValueError, match=message):
        Ellipsoid(center, rotation, semi_axes)
