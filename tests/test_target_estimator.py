"""The attention target estimator on analytic scenes: exact silhouettes against the ray-cast
renderer, patch coverage, occlusion, the sliding window, the density's area exponent, and bad
input."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from knows_drake.attention.target import (
    AttentionTargetEstimator,
    FrameRecord,
    TargetEstimatorConfig,
    TargetEstimatorState,
    Visibility,
    attention_mass,
    densities,
    patch_coverage,
    project_ellipsoid,
    project_ellipsoids,
    project_ellipsoids_reference,
    rasterise_scene,
    rasterise_silhouette,
    select_target,
    step,
    unoccluded_areas,
    window_totals,
)
from knows_drake.geometry import Ellipsoid
from knows_drake.geometry.camera import back_project
from knows_drake.perception.synthetic import look_at, pinhole, render
from knows_drake.values import CameraInfo, Pose

SIZE = 128
G = 16
P_WC = np.array([0.8, 0.0, 0.6])
GREY = (90, 90, 90)


def make_camera(p_WC=P_WC, target=(0.0, 0.0, 0.05), size=SIZE, R_WC=None) -> CameraInfo:
    p_WC = np.asarray(p_WC, float)
    R_WC = look_at(p_WC, target) if R_WC is None else R_WC
    return CameraInfo(
        name="agentview",
        width=size,
        height=size,
        fovy_deg=45.0,
        K=pinhole(size),
        X_WC=Pose(p_WC, R_WC),
        X_WC_gl=Pose(p_WC, R_WC @ np.diag([1.0, -1.0, -1.0])),
        near=0.01,
        far=10.0,
    )


def rotation_about(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rendered_labels(camera: CameraInfo, objects: dict) -> np.ndarray:
    """The analytic renderer's label image (-1: nothing), objects in dict order."""
    p_WC, R_WC = camera.X_WC.translation, camera.X_WC.rotation
    items = [(name, e, GREY) for name, e in objects.items()]
    _, masks = render("cam", camera.K, R_WC, p_WC, camera.width, items)
    return masks.label_image


def silhouette_mask(ellipsoid: Ellipsoid, camera: CameraInfo) -> np.ndarray:
    mask, _ = rasterise_silhouette(
        project_ellipsoid(ellipsoid, camera), 0, camera.height, camera.width
    )
    return mask


def iou(a, b) -> float:
    return np.sum(a & b) / np.sum(a | b)


def grid_for(camera: CameraInfo, objects: dict, masses: dict) -> np.ndarray:
    """An attention grid giving each named object exactly `masses[name]`, spread over its
    patches in proportion to coverage (the objects' patches must not overlap)."""
    grid = np.zeros((G, G))
    for name, mass in masses.items():
        coverage = patch_coverage(silhouette_mask(objects[name], camera), G)
        assert np.all(grid[coverage > 0] == 0), "objects share a patch"
        grid += mass * coverage / np.sum(coverage**2)
    assert grid.sum() <= 1.0
    return grid


LEFT = Ellipsoid.sphere([0.0, -0.2, 0.05], 0.04)
RIGHT = Ellipsoid.sphere([0.0, 0.2, 0.05], 0.04)
BIG = Ellipsoid.sphere([0.0, 0.2, 0.08], 0.08)
SCENE = {"left": LEFT, "right": RIGHT}


# ----------------------------------------------------------------------------- projection


@pytest.mark.parametrize(
    "ellipsoid, camera",
    [
        (Ellipsoid.sphere([0.0, 0.0, 0.05], 0.05), make_camera()),
        (
            Ellipsoid([0.1, -0.15, 0.06], rotation_about([1, 2, 3], 0.7), [0.09, 0.03, 0.05]),
            make_camera(),
        ),
        (  # cut by the image border: the mask is clipped
            Ellipsoid([0.0, 0.38, 0.05], rotation_about([0, 0, 1], 0.4), [0.12, 0.04, 0.03]),
            make_camera(),
        ),
        (  # close and oblique, seen from the side
            Ellipsoid([0.3, 0.1, 0.1], rotation_about([1, -1, 0], 1.1), [0.1, 0.02, 0.06]),
            make_camera([0.3, 0.6, 0.3], target=(0.3, 0.0, 0.05)),
        ),
        (  # a rod passing beside the camera, partly behind it: the outline is not an ellipse
            Ellipsoid([0.0, 0.15, 0.0], np.eye(3), [0.6, 0.05, 0.05]),
            make_camera([0.0, 0.0, 0.0], R_WC=look_at([0, 0, 0], [1.0, 0.0, 0.0])),
        ),
    ],
)
def test_silhouette_matches_the_analytic_renderer(ellipsoid, camera):
    rendered = rendered_labels(camera, {"o": ellipsoid}) == 0
    mask = silhouette_mask(ellipsoid, camera)
    assert rendered.sum() > 50
    assert iou(mask, rendered) > 0.95


def test_straddling_outline_uses_the_front_nappe_only():
    camera = make_camera([0.0, 0.0, 0.0], R_WC=look_at([0, 0, 0], [1.0, 0.0, 0.0]))
    rod = Ellipsoid([0.0, 0.15, 0.0], np.eye(3), [0.6, 0.05, 0.05])
    silhouettes = project_ellipsoid(rod, camera)
    assert silhouettes.status == (Visibility.IN_VIEW,)
    mask = silhouette_mask(rod, camera)
    # The rod lies to the camera's left (+y world is -x optical): nothing on the right half.
    assert mask[:, : SIZE // 2].sum() > 0 and mask[:, SIZE // 2 + 1 :].sum() == 0


def test_entry_depth_back_projects_onto_the_surface():
    """Projection and knows_drake.geometry.camera.back_project share the pixel convention."""
    camera = make_camera()
    ellipsoid = Ellipsoid([0.05, 0.1, 0.06], rotation_about([0, 1, 1], 0.5), [0.07, 0.04, 0.05])
    mask, depth = rasterise_silhouette(project_ellipsoid(ellipsoid, camera), 0, SIZE, SIZE)
    v, u = np.nonzero(mask)
    p_W = back_project(camera.K, camera.X_WC.rotation, camera.X_WC.translation, u, v, depth[v, u])
    local = (p_W - ellipsoid.center) @ ellipsoid.rotation / ellipsoid.semi_axes
    np.testing.assert_allclose(np.sum(local**2, axis=1), 1.0, atol=1e-9)
    # and the centre's projection lies inside the mask, at the pixel the pinhole model gives
    p_C = camera.X_WC.rotation.T @ (ellipsoid.center - camera.X_WC.translation)
    u_c, v_c = (camera.K @ (p_C / p_C[2]))[:2]
    assert mask[round(v_c), round(u_c)]


def test_objects_behind_around_or_beside_the_camera_are_not_projected():
    camera = make_camera()
    forward = camera.X_WC.rotation[:, 2]
    behind = Ellipsoid.sphere(P_WC - 0.5 * forward, 0.1)
    around = Ellipsoid.sphere(P_WC + 0.02 * forward, 0.1)  # the camera centre is inside
    beside = Ellipsoid.sphere(P_WC + 0.5 * forward + 2.0 * camera.X_WC.rotation[:, 0], 0.05)
    silhouettes = project_ellipsoids(
        np.array([e.center for e in (behind, around, beside)]),
        np.array([e.rotation for e in (behind, around, beside)]),
        np.array([e.semi_axes for e in (behind, around, beside)]),
        camera,
    )
    assert silhouettes.status == (
        Visibility.BEHIND_CAMERA,
        Visibility.CAMERA_INSIDE,
        Visibility.OUTSIDE_VIEW,
    )
    raster = rasterise_scene(silhouettes, SIZE, SIZE, G)
    assert np.all(raster.area == 0) and np.all(raster.coverage == 0)

    objects = {"behind": behind, "around": around, "beside": beside, "left": LEFT}
    grid = grid_for(camera, objects, {"left": 0.3})
    _, estimate = step(
        TargetEstimatorConfig(window=1), TargetEstimatorState(), grid, objects, camera
    )
    assert estimate.target == "left"
    assert estimate.not_visible == {
        "behind": "behind the camera",
        "around": "the camera centre is inside the ellipsoid",
        "beside": "outside the field of view",
    }
    assert estimate.frame_mass["behind"] == 0.0 and estimate.density["around"] == 0.0
    assert set(estimate.obstacles) == {"behind", "around", "beside"}


def test_compiled_projection_matches_the_numpy_reference(rng):
    camera = make_camera()
    forward = camera.X_WC.rotation[:, 2]
    n = 12
    centres = np.vstack(
        [
            rng.uniform([-0.3, -0.4, 0.0], [0.4, 0.4, 0.2], (n, 3)),
            [P_WC - 0.5 * forward, P_WC + 0.01 * forward, P_WC + 0.05 * forward],
        ]
    )  # table objects, then behind, around and straddling the camera
    rotations = np.stack([rotation_about(rng.normal(size=3), rng.uniform(0, 3)) for _ in centres])
    semi_axes = rng.uniform(0.02, 0.1, (len(centres), 3))
    compiled = project_ellipsoids(centres, rotations, semi_axes, camera)
    reference = project_ellipsoids_reference(centres, rotations, semi_axes, camera)
    assert compiled.status == reference.status
    assert {Visibility.BEHIND_CAMERA, Visibility.CAMERA_INSIDE} <= set(compiled.status)
    np.testing.assert_array_equal(compiled.boxes, reference.boxes)
    for name in ("S", "l", "k"):
        np.testing.assert_allclose(getattr(compiled, name), getattr(reference, name), rtol=1e-9)


# ----------------------------------------------------------------------------- coverage, mass


def test_a_mask_covering_exactly_one_patch():
    mask = np.zeros((SIZE, SIZE), bool)
    mask[16:24, 24:32] = True  # patch (2, 3) at 8 px per patch
    coverage = patch_coverage(mask, G)
    expected = np.zeros((G, G))
    expected[2, 3] = 1.0
    np.testing.assert_array_equal(coverage, expected)
    mask[16:20, 32:40] = True  # half of patch (2, 4)
    assert patch_coverage(mask, G)[2, 4] == 0.5
    assert patch_coverage(mask, G).sum() == 1.5


def test_patches_of_a_non_square_image():
    mask = np.zeros((96, 160), bool)  # 6 x 10 px patches
    mask[90:96, 150:160] = True
    coverage = patch_coverage(mask, G)
    assert coverage[15, 15] == 1.0 and coverage.sum() == 1.0


def test_overlapping_objects_both_get_mass_and_split_the_area():
    camera = make_camera()
    back = Ellipsoid.sphere([0.0, 0.0, 0.06], 0.06)
    on_ray = back.center + 0.3 * (P_WC - back.center)
    front = Ellipsoid.sphere(on_ray + [0.0, 0.04, 0.0], 0.03)  # nearer, partly in front of back
    objects = {"back": back, "front": front}
    masks = {name: silhouette_mask(e, camera) for name, e in objects.items()}
    assert np.any(masks["back"] & masks["front"])
    overlap_patch = np.unravel_index(
        np.argmax(patch_coverage(masks["back"] & masks["front"], G)), (G, G)
    )
    grid = np.zeros((G, G))
    grid[overlap_patch] = 0.5
    _, estimate = step(
        TargetEstimatorConfig(window=1), TargetEstimatorState(), grid, objects, camera
    )
    for name in objects:
        assert estimate.frame_mass[name] == pytest.approx(
            0.5 * patch_coverage(masks[name], G)[overlap_patch]
        )
        assert estimate.frame_mass[name] > 0.1
    # the front object keeps its whole silhouette; the back one loses the overlap
    labels = rendered_labels(camera, objects)
    assert estimate.frame_area["front"] == pytest.approx(masks["front"].mean())
    assert estimate.frame_area["back"] == pytest.approx(np.mean(labels == 0))
    assert estimate.frame_area["back"] < 0.9 * masks["back"].mean()


def test_fused_raster_matches_the_reference_and_the_renderer(rng):
    camera = make_camera()
    objects = {}
    for i in range(7):
        axis = rng.normal(size=3)
        objects[f"o{i}"] = Ellipsoid(
            rng.uniform([-0.2, -0.3, 0.02], [0.3, 0.3, 0.1]),
            rotation_about(axis, rng.uniform(0, np.pi)),
            rng.uniform(0.02, 0.08, 3),
        )
    ellipsoids = list(objects.values())
    silhouettes = project_ellipsoids(
        np.array([e.center for e in ellipsoids]),
        np.array([e.rotation for e in ellipsoids]),
        np.array([e.semi_axes for e in ellipsoids]),
        camera,
    )
    raster = rasterise_scene(silhouettes, SIZE, SIZE, G)
    references = [rasterise_silhouette(silhouettes, i, SIZE, SIZE) for i in range(len(ellipsoids))]
    np.testing.assert_allclose(
        raster.coverage, np.stack([patch_coverage(mask, G) for mask, _ in references]), atol=1e-12
    )
    np.testing.assert_allclose(raster.area, unoccluded_areas([d for _, d in references]))
    labels = rendered_labels(camera, objects)
    np.testing.assert_array_equal(raster.labels, labels)  # same z-buffer as the ray caster
    assert len(np.unique(labels)) > 5  # the scene has occlusions but most objects show
    grid = rng.dirichlet(np.ones(G * G)).reshape(G, G) * 0.7
    np.testing.assert_allclose(
        attention_mass(grid, raster.coverage),
        [np.sum(grid * patch_coverage(mask, G)) for mask, _ in references],
    )


# ----------------------------------------------------------------------------- the window


def run(estimator, grids, objects=SCENE, camera=None):
    camera = camera or make_camera()
    return [estimator.update(grid, objects, camera) for grid in grids]


def test_the_attended_object_becomes_the_target_once_the_window_fills():
    camera = make_camera()
    estimator = AttentionTargetEstimator(TargetEstimatorConfig(window=4))
    grid = grid_for(camera, SCENE, {"left": 0.4, "right": 0.05})
    estimates = run(estimator, [grid] * 5, camera=camera)
    for k, estimate in enumerate(estimates[:3], start=1):
        assert estimate.abstained and estimate.reason == f"warming up: {k} of 4 frames"
        assert estimate.obstacles == ("left", "right")
    for estimate in estimates[3:]:
        assert estimate.target == "left" and not estimate.abstained
        assert estimate.obstacles == ("right",)
        assert estimate.frames == 4
        assert estimate.window_mass["left"] == pytest.approx(4 * 0.4)
        assert estimate.margin == pytest.approx(1 - 0.05 / 0.4)


def test_a_near_tie_abstains():
    camera = make_camera()
    estimator = AttentionTargetEstimator(TargetEstimatorConfig(window=3, delta=0.1))
    grid = grid_for(camera, SCENE, {"left": 0.2, "right": 0.19})  # same size: d ratio 0.95
    estimate = run(estimator, [grid] * 3, camera=camera)[-1]
    assert estimate.abstained and "margin" in estimate.reason
    assert estimate.margin == pytest.approx(1 - 0.19 / 0.2, rel=1e-6)
    assert estimate.obstacles == ("left", "right")
    exact = grid_for(camera, SCENE, {"left": 0.2, "right": 0.2})
    tied = AttentionTargetEstimator(TargetEstimatorConfig(window=1, delta=0.0))
    assert run(tied, [exact], camera=camera)[0].abstained  # an exact tie never names a target


def test_the_window_forgets_old_frames():
    camera = make_camera()
    K = 5
    estimator = AttentionTargetEstimator(TargetEstimatorConfig(window=K))
    on_left = grid_for(camera, SCENE, {"left": 0.4, "right": 0.02})
    on_right = grid_for(camera, SCENE, {"left": 0.02, "right": 0.4})
    before = run(estimator, [on_left] * 8, camera=camera)
    after = run(estimator, [on_right] * K, camera=camera)
    assert before[-1].target == "left"
    assert after[0].target == "left"  # one frame of 5 does not overturn the window
    assert "right" not in [e.target for e in after[:2]]
    assert after[-1].target == "right"
    assert after[-1].window_mass["left"] == pytest.approx(K * 0.02)  # old frames gone


def test_beta_trades_mass_against_area():
    """Same mass on a small and a large object: beta < 0 picks the small one, beta > 0 the large
    one, beta = 0 (mass alone) ties."""
    camera = make_camera()
    objects = {"small": LEFT, "big": BIG}
    grid = grid_for(camera, objects, {"small": 0.3, "big": 0.3})

    def decide(beta):
        config = TargetEstimatorConfig(window=1, beta=beta)
        return step(config, TargetEstimatorState(), grid, objects, camera)[1]

    negative = decide(-0.5)
    assert negative.frame_area["big"] > 3 * negative.frame_area["small"]
    assert negative.target == "small"
    ratio = negative.frame_area["big"] / negative.frame_area["small"]
    assert negative.density["small"] / negative.density["big"] == pytest.approx(ratio**0.5)
    assert decide(0.0).abstained
    assert decide(0.5).target == "big"


def test_relative_margin_is_scale_invariant_and_absolute_is_not():
    camera = make_camera()
    strong = grid_for(camera, SCENE, {"left": 0.2, "right": 0.1})
    relative = TargetEstimatorConfig(window=1, delta=0.3)
    gap = step(relative, TargetEstimatorState(), strong, SCENE, camera)[1].margin
    gap *= step(relative, TargetEstimatorState(), strong, SCENE, camera)[1].density["left"]
    absolute = TargetEstimatorConfig(window=1, delta=0.5 * gap, margin="absolute")
    for scale in (1.0, 0.01):
        assert step(relative, TargetEstimatorState(), strong * scale, SCENE, camera)[1].target == (
            "left"
        )
    assert step(absolute, TargetEstimatorState(), strong, SCENE, camera)[1].target == "left"
    weak = step(absolute, TargetEstimatorState(), strong * 0.01, SCENE, camera)[1]
    assert weak.abstained


def test_a_single_candidate_is_the_target_when_its_density_is_positive():
    camera = make_camera()
    config = TargetEstimatorConfig(window=1, delta=1.0)
    grid = grid_for(camera, SCENE, {"left": 0.3})
    estimate = step(config, TargetEstimatorState(), grid, {"left": LEFT}, camera)[1]
    assert estimate.target == "left" and estimate.obstacles == ()
    zero = step(config, TargetEstimatorState(), np.zeros((G, G)), {"left": LEFT}, camera)[1]
    assert zero.abstained and zero.obstacles == ("left",)


def test_disappearing_and_reappearing_objects():
    camera = make_camera()
    K = 3
    estimator = AttentionTargetEstimator(TargetEstimatorConfig(window=K))
    grid = grid_for(camera, SCENE, {"left": 0.4, "right": 0.05})
    run(estimator, [grid] * K, camera=camera)
    gone = estimator.update(grid, {"right": RIGHT}, camera)  # "left" is no longer tracked
    assert gone.target == "left"  # two of the three frames still attend it
    assert gone.obstacles == ("right",)
    assert "left" not in gone.frame_mass and gone.window_mass["left"] == pytest.approx(0.8)
    unknown = estimator.update(grid, {"left": None, "right": RIGHT}, camera)
    assert unknown.not_visible["left"] == "no ellipsoid" and unknown.frame_mass["left"] == 0.0
    assert unknown.obstacles == ("right",)
    for _ in range(K):
        latest = estimator.update(grid, {"right": RIGHT}, camera)
    assert "left" not in latest.density and latest.target == "right"
    back = estimator.update(grid, SCENE, camera)
    assert back.window_mass["left"] == pytest.approx(0.4)
    estimator.reset()
    assert estimator.update(grid, SCENE, camera).reason == f"warming up: 1 of {K} frames"


def test_fully_occluded_objects_keep_mass_but_get_no_density():
    camera = make_camera()
    hidden = Ellipsoid.sphere([0.0, 0.0, 0.06], 0.02)
    cover = Ellipsoid.sphere(hidden.center + 0.4 * (P_WC - hidden.center), 0.04)  # in front
    objects = {"hidden": hidden, "cover": cover}
    grid = np.zeros((G, G))
    grid[patch_coverage(silhouette_mask(hidden, camera), G) > 0] = 0.01
    estimate = step(TargetEstimatorConfig(window=1), TargetEstimatorState(), grid, objects, camera)[
        1
    ]
    assert estimate.not_visible == {"hidden": "fully occluded by other objects"}
    assert estimate.frame_mass["hidden"] > 0 and estimate.density["hidden"] == 0.0
    assert estimate.target == "cover"


# ----------------------------------------------------------------------------- bad input


def test_bad_grids_abstain_without_touching_the_window():
    camera = make_camera()
    config = TargetEstimatorConfig(window=2)
    grid = grid_for(camera, SCENE, {"left": 0.4})
    state, _ = step(config, TargetEstimatorState(), grid, SCENE, camera)
    nan = grid.copy()
    nan[3, 4] = np.nan
    negative = grid.copy()
    negative[0, 0] = -0.1
    for bad, words in ((nan, "non-finite"), (negative, "negative"), (grid * 3, "sums to")):
        after, estimate = step(config, state, bad, SCENE, camera)
        assert after is state
        assert (
            estimate.abstained and words in estimate.reason and "invalid frame" in estimate.reason
        )
        assert estimate.obstacles == ("left", "right")
        assert estimate.frames == 1 and estimate.window_mass["left"] == pytest.approx(0.4)
    tiny_negative = grid.copy()
    tiny_negative[0, 0] = -1e-9  # rounding noise is clipped, not rejected
    assert step(config, state, tiny_negative, SCENE, camera)[1].target == "left"


def test_wiring_errors_raise():
    camera = make_camera()
    state = TargetEstimatorState()
    config = TargetEstimatorConfig()
    with pytest.raises(ValueError, match=r"shape \(16, 16\)"):
        step(config, state, np.zeros((14, 14)), SCENE, camera)
    with pytest.raises(ValueError, match="must be an Ellipsoid"):
        step(config, state, np.zeros((G, G)), {"left": (0, 0, 0)}, camera)
    with pytest.raises(ValueError, match="smaller than"):
        step(config, state, np.zeros((G, G)), SCENE, make_camera(size=8))
    with pytest.raises(ValueError, match="must map names"):
        step(config, state, np.zeros((G, G)), [LEFT], camera)


def test_no_tracked_objects_abstains():
    estimate = step(
        TargetEstimatorConfig(window=1), TargetEstimatorState(), np.zeros((G, G)), {}, make_camera()
    )[1]
    assert estimate.abstained and estimate.reason == "no tracked objects"
    assert estimate.obstacles == ()


@pytest.mark.parametrize(
    "changes, words",
    [
        (dict(window=0), "window"),
        (dict(window=2.5), "integer"),
        (dict(beta=math.nan), "beta"),
        (dict(delta=1.5), "relative"),
        (dict(delta=-1.0, margin="absolute"), "non-negative"),
        (dict(margin="ratio"), "margin"),
        (dict(window=5, min_frames=6), "min_frames"),
        (dict(min_area=1.0), "min_area"),
        (dict(grid_size=0), "grid_size"),
    ],
)
def test_config_validation(changes, words):
    with pytest.raises(ValueError, match=words):
        TargetEstimatorConfig(**changes)


# ----------------------------------------------------------------------------- pieces, purity


def test_step_is_pure_and_state_copies_as_itself():
    camera = make_camera()
    config = TargetEstimatorConfig(window=2)
    grid = grid_for(camera, SCENE, {"right": 0.4})
    state, _ = step(config, TargetEstimatorState(), grid, SCENE, camera)
    first = step(config, state, grid, SCENE, camera)
    second = step(config, state, grid, SCENE, camera)
    assert first[1].target == second[1].target == "right"
    assert dict(first[1].density) == dict(second[1].density)
    assert len(state.frames) == 1
    assert copy.deepcopy(state) is state


def test_window_pieces():
    frames = (
        FrameRecord(mass={"a": 0.2, "b": 0.1}, area={"a": 0.01, "b": 0.04}),
        FrameRecord(mass={"b": 0.3}, area={"b": 0.04}),
    )
    mass, area = window_totals(frames)
    assert list(mass) == ["b", "a"]
    assert mass == pytest.approx({"a": 0.2, "b": 0.4}) and area == pytest.approx(
        {"a": 0.01, "b": 0.08}
    )
    density = densities(mass, area, beta=-0.5, min_area=0.006, frames=2)
    assert density == pytest.approx({"a": 0.0, "b": 0.4 / 0.08**0.5})  # a: mean area too small
    config = TargetEstimatorConfig(delta=0.1)
    assert select_target({"a": 0.0, "b": 0.0}, config)[0] is None
    assert select_target({"a": 1.0, "b": 0.95}, config)[0] is None
    assert select_target({"a": 1.0, "b": 0.85}, config)[0] == "a"
