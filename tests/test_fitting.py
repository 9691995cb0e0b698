import numpy as np
import pytest
from hypothesis import given, settings

from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid
from knows_drake.kinematic import random_rotation

from .strategies import seeds


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_fit_encloses_every_point_and_is_tight_for_ellipsoid_samples(seed):
    rng = np.random.default_rng(seed)
    truth = Ellipsoid(rng.normal(size=3), random_rotation(rng), rng.uniform(0.02, 0.2, 3))
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    surface = truth.center + (directions * truth.semi_axes) @ truth.rotation.T
    fit = fit_enclosing_ellipsoid(surface)
    # Contains every point (to solver tolerance): scale the points in by 1e-4 relative.
    assert fit.contains(fit.center + (surface - fit.center) * (1 - 1e-4)).all()
    assert fit.volume == pytest.approx(truth.volume, rel=0.05)
    np.testing.assert_allclose(fit.center, truth.center, atol=0.01)


def test_box_corners_give_the_box_circumscribing_ellipsoid():
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-2, 2) for z in (-3, 3)]) * 0.01
    fit = fit_enclosing_ellipsoid(corners)
    np.testing.assert_allclose(
        np.sort(fit.semi_axes), np.sqrt(3) * np.array([1, 2, 3]) * 0.01, rtol=1e-3
    )


@pytest.mark.parametrize("case", ["single point", "repeated point", "segment", "plane"])
def test_degenerate_sets_get_a_padded_ellipsoid(case):
    rng = np.random.default_rng(0)
    points = {
        "single point": np.array([[0.1, 0.2, 0.3]]),
        "repeated point": np.tile([0.1, 0.2, 0.3], (10, 1)),
        "segment": np.outer(np.linspace(0, 1, 20), [0.1, 0.0, 0.0]),
        "plane": np.column_stack([rng.uniform(-0.1, 0.1, (200, 2)), np.zeros(200)]),
    }[case]
    fit = fit_enclosing_ellipsoid(points, min_semi_axis=0.004)
    assert fit.semi_axes.min() >= 0.004 - 1e-12
    assert fit.contains(fit.center + (points - fit.center) * (1 - 1e-4)).all()


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 2)), "shape"),
        (np.array([[0.0, np.nan, 0.0]] * 5), "finite"),
    ],
)
def test_bad_points_are_rejected(points, message):
    with pytest.raises(ValueError, match=message):
        fit_enclosing_ellipsoid(points)
