"""Perception on analytic renderings (exact geometry, no simulator): fitting, tracking,
occlusion, identity swaps, noise models and bad input."""

import dataclasses

import numpy as np
import pytest

from knows_drake.geometry import Ellipsoid
from knows_drake.perception import (
    CameraFrame,
    ObjectEllipsoidTracker,
    ObjectMasks,
    PerceptionNoise,
    SimulatorSegmenter,
    TrackerConfig,
    TrackStatus,
    carried_extent,
    end_effector_ellipsoid,
    obstacles_from_tracks,
)
from knows_drake.perception.synthetic import look_at, pinhole, render

SIZE = 128
CAMERAS = (("front", np.array([0.8, 0.0, 0.6])), ("side", np.array([0.1, 0.8, 0.5])))
RED = ("red", Ellipsoid(np.array([0.0, 0.0, 0.05]), np.eye(3), np.array([0.04, 0.04, 0.05])))
BLUE = ("blue", Ellipsoid(np.array([0.15, 0.08, 0.04]), np.eye(3), np.array([0.06, 0.03, 0.04])))
COLOURS = {
    "red": (200, 30, 30),
    "blue": (30, 30, 200),
    "red2": (200, 30, 30),
    "grey": (90, 90, 90),
    "grey2": (60, 60, 60),
}


def observe(objects, cameras=CAMERAS):
    """frames, masks of [(label, ellipsoid)] seen by `cameras`."""
    frames, masks = [], {}
    for name, p_WC in cameras:
        frame, frame_masks = render(
            name,
            pinhole(SIZE),
            look_at(p_WC, [0.05, 0.0, 0.05]),
            p_WC,
            SIZE,
            [(label, e, COLOURS[label]) for label, e in objects],
        )
        frames.append(frame)
        masks[name] = frame_masks
    return frames, masks


def moved(objects, label, offset):
    return [(n, e.translated(offset) if n == label else e) for n, e in objects]


def test_object_masks_validate_and_resolve_overlaps():
    with pytest.raises(ValueError, match="duplicate"):
        ObjectMasks(("a", "a"), np.zeros((2, 2), int))
    with pytest.raises(ValueError, match="must lie in"):
        ObjectMasks(("a",), np.full((2, 2), 3))
    with pytest.raises(ValueError, match="2-D integer"):
        ObjectMasks(("a",), np.zeros((2, 2)))
    a = np.array([[1, 1], [0, 0]], bool)
    b = np.array([[0, 1], [0, 1]], bool)
    masks = ObjectMasks.from_masks({"a": a, "b": b}, (2, 2))
    assert masks.mask("a").tolist() == [[True, False], [False, False]]  # b wins the overlap
    assert masks.pixel_counts() == {"a": 1, "b": 2}
    assert not masks.mask("unknown").any()


def test_simulator_segmenter_names_objects_and_ignores_other_ids():
    segmenter = SimulatorSegmenter(("robot", "bowl", "plate", "table"), ("plate", "bowl"))
    ids = np.array([[0, 1, 2], [3, -1, 17]])
    masks = segmenter.segment("agentview", segmentation=ids)
    assert masks.labels == ("plate", "bowl")
    assert masks.label_image.tolist() == [[-1, 1, 0], [-1, -1, -1]]
    with pytest.raises(ValueError, match="not segmentation instances"):
        SimulatorSegmenter(("robot",), ("bowl",))


def test_initial_fit_is_accurate_and_encloses_the_seen_surface():
    frames, masks = observe([RED, BLUE])
    state = ObjectEllipsoidTracker().initialize(frames, masks)
    for label, truth in (RED, BLUE):
        track = state.track(label)
        assert track.status is TrackStatus.TRACKED
        assert np.linalg.norm(track.center - truth.center) < 3e-3
        seen = np.concatenate([f.back_project(masks[f.name].mask(label)) for f in frames])
        assert track.ellipsoid.contains(seen).all()
        assert set(track.references) == {"front", "side"}


def test_moving_object_is_tracked_with_its_velocity():
    tracker = ObjectEllipsoidTracker()
    objects = [RED, BLUE]
    state = tracker.initialize(*observe(objects))
    velocity = np.array([0.2, -0.1, 0.0])  # m/s
    for k in range(1, 9):
        now = moved(objects, "red", velocity * 0.05 * k)
        state = tracker.update(state, *observe(now), 0.05 * k)
        track = state.track("red")
        assert track.status is TrackStatus.TRACKED
        assert np.linalg.norm(track.center - now[0][1].center) < 8e-3
    np.testing.assert_allclose(track.velocity, velocity, atol=0.03)
    assert np.linalg.norm(state.track("blue").velocity) < 1e-3
    assert tracker.update(state, *observe(now), state.time) is state  # same time: unchanged


def test_occluded_object_freezes_and_resumes():
    tracker = ObjectEllipsoidTracker()
    state = tracker.initialize(*observe([RED]))
    last = state.track("red").center.copy()
    # Occluders halfway to each camera hide the object while it moves.
    target = moved([RED], "red", [0.02, 0, 0])[0]
    occluders = [
        (name, Ellipsoid.sphere((p_WC + target[1].center) / 2, 0.06))
        for name, (_, p_WC) in zip(("grey", "grey2"), CAMERAS, strict=True)
    ]
    hidden = [target, *occluders]
    state = tracker.update(state, *observe(hidden), 0.05)
    track = state.track("red")
    assert track.status is TrackStatus.FROZEN and "frozen" in track.reason
    np.testing.assert_array_equal(track.center, last)
    assert not track.velocity.any()
    assert obstacles_from_tracks(state.tracks)[0].ellipsoid.center.tolist() == last.tolist()
    state = tracker.update(state, *observe([hidden[0]]), 0.10)
    assert state.track("red").status is TrackStatus.TRACKED
    assert np.linalg.norm(state.track("red").center - hidden[0][1].center) < 5e-3


def test_dropped_frames_freeze_or_fall_back_to_the_other_camera():
    tracker = ObjectEllipsoidTracker()
    objects = [RED, BLUE]
    state = tracker.initialize(*observe(objects))
    frames, masks = observe(moved(objects, "red", [0.01, 0, 0]))
    one = tracker.update(state, frames[1:], {"side": masks["side"]}, 0.05)
    assert one.track("red").status is TrackStatus.TRACKED
    assert np.linalg.norm(one.track("red").center - (RED[1].center + [0.01, 0, 0])) < 5e-3
    none = tracker.update(state, [], {}, 0.05)
    assert all(t.status is TrackStatus.FROZEN and "no frames" in t.reason for t in none.tracks)


@pytest.mark.parametrize("second", ["blue", "red2"])  # different colour / the same colour
def test_label_swap_is_undone_by_colour_and_position(second):
    tracker = ObjectEllipsoidTracker()
    other = (second, BLUE[1])
    state = tracker.initialize(*observe([RED, other]))
    noise = PerceptionNoise(swap_labels=["red", second], swap_after=0.1)
    rng = np.random.default_rng(0)
    for k in range(1, 6):
        frames, masks = noise.apply(*observe([RED, other]), 0.05 * k, rng)
        state = tracker.update(state, frames, masks, 0.05 * k)
        for label, truth in (RED, other):
            assert np.linalg.norm(state.track(label).center - truth.center) < 5e-3, (k, label)
        swapped = 0.05 * k >= 0.1
        assert state.track("red").mask_label == (second if swapped else "red")
        if k == 2:  # the step of the swap
            assert "re-associated" in state.track("red").reason


def test_object_knocked_away_is_reacquired():
    tracker = ObjectEllipsoidTracker()
    state = tracker.initialize(*observe([RED, BLUE]))
    now = moved([RED, BLUE], "red", [-0.15, -0.1, 0])
    state = tracker.update(state, *observe(now), 0.05)
    track = state.track("red")
    assert track.status is TrackStatus.TRACKED and "re-acquired" in track.reason
    assert np.linalg.norm(track.center - now[0][1].center) < 1e-2


def test_object_cut_by_the_border_is_refit_once_in_view():
    tracker = ObjectEllipsoidTracker()
    start = moved([RED], "red", [0.0, -0.37, 0.0])  # half outside the front camera
    cameras = CAMERAS[:1]
    state = tracker.initialize(*observe(start, cameras))
    assert state.track("red").provisional
    state = tracker.update(state, *observe([RED], cameras), 0.05)
    track = state.track("red")
    assert not track.provisional and "refitted" in track.reason
    in_view = tracker.initialize(*observe([RED], cameras)).track("red")  # as if seen at t = 0
    np.testing.assert_allclose(track.center, in_view.center, atol=1e-6)
    np.testing.assert_allclose(track.ellipsoid.semi_axes, in_view.ellipsoid.semi_axes, atol=1e-6)


NOISES = {
    "erosion": PerceptionNoise(mask_erosion_px=2),
    "dilation": PerceptionNoise(mask_dilation_px=2),
    "drops": PerceptionNoise(drop_probability=0.5),
    "depth": PerceptionNoise(depth_noise_std=0.005, depth_dropout=0.1),
    "swap": PerceptionNoise(swap_labels=["red", "blue"], swap_after=0.2),
}


@pytest.mark.parametrize("name", sorted(NOISES))
def test_tracker_degrades_gracefully_under_noise(name, caplog):
    noise, tracker, rng = NOISES[name], ObjectEllipsoidTracker(), np.random.default_rng(1)
    objects = [RED, BLUE]
    state = tracker.initialize(*noise.apply(*observe(objects), 0.0, rng))
    for k in range(1, 16):
        objects = moved(objects, "red", [0.004, 0.0, 0.0])
        state = tracker.update(state, *noise.apply(*observe(objects), 0.05 * k, rng), 0.05 * k)
        for label, truth in objects:
            track = state.track(label)
            assert track.ellipsoid is not None and track.ellipsoid.semi_axes.min() >= 0.01
            assert np.linalg.norm(track.center - truth.center) < 0.03, (name, k, label)
            if track.status is TrackStatus.FROZEN:
                assert track.reason


def test_missing_or_bad_data_gets_a_status_never_a_degenerate_ellipsoid():
    far_away = ("red", Ellipsoid.sphere(np.array([0.0, 0.0, -5.0]), 0.05))  # behind the cameras
    frames, masks = observe([far_away, BLUE])
    # One pixel of "red" with depth, and a third object whose depth is all NaN.
    front = frames[0]
    labels = masks["front"].label_image.copy()
    labels[0, 0] = 0
    nan_depth = front.depth.copy()
    nan_depth[labels == 1] = np.nan
    frames = [dataclasses.replace(front, depth=nan_depth)]
    masks = {"front": ObjectMasks(("red", "blue"), labels)}
    state = ObjectEllipsoidTracker().initialize(frames, masks, labels=["red", "blue", "ghost"])
    assert state.track("red").status is TrackStatus.TOO_FEW_POINTS
    assert "valid depth points" in state.track("red").reason
    assert state.track("blue").status is TrackStatus.TOO_FEW_POINTS  # all NaN
    assert state.track("ghost").status is TrackStatus.NOT_VISIBLE
    assert all(t.ellipsoid is None for t in state.tracks)
    assert obstacles_from_tracks(state.tracks) == ()
    with pytest.raises(ValueError, match="finite"):
        ObjectEllipsoidTracker().update(state, frames, masks, float("nan"))
    with pytest.raises(ValueError, match="depth must be"):
        CameraFrame("c", np.zeros(3), np.eye(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        CameraFrame("c", np.zeros((2, 2)), np.eye(3) * np.nan, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="min_visible_fraction|fractions"):
        TrackerConfig(min_visible_fraction=0.0)


def test_obstacles_leave_out_the_excluded_and_unfitted():
    state = ObjectEllipsoidTracker().initialize(*observe([RED, BLUE]), labels=["red", "blue", "x"])
    assert [o.name for o in obstacles_from_tracks(state.tracks)] == ["red", "blue"]
    assert [o.name for o in obstacles_from_tracks(state.tracks, exclude=["red"])] == ["blue"]


def test_end_effector_ellipsoid_default_and_carrying():
    R_WE = look_at([0, 0, 0], [0, 0, -1])  # gripper pointing down
    p_WE = np.array([0.1, 0.2, 1.0])
    default = end_effector_ellipsoid(R_WE, p_WE)
    np.testing.assert_allclose(default.semi_axes, (0.135, 0.037, 0.092))
    np.testing.assert_allclose(default.center, p_WE + R_WE @ [-0.008, 0, -0.07])
    carrying = end_effector_ellipsoid(R_WE, p_WE, carried=(0.05, 0.12))
    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (0, 0.12)])
    assert carrying.contains(p_WE + corners @ R_WE.T).all()
    surface = np.random.default_rng(0).normal(size=(200, 3))
    surface /= np.linalg.norm(surface, axis=1, keepdims=True)
    gripper_points = default.center + (surface * default.semi_axes) @ default.rotation.T
    assert carrying.contains(gripper_points).all()
    assert carrying.semi_axes[2] > default.semi_axes[2]  # taller
    with pytest.raises(ValueError, match="positive"):
        end_effector_ellipsoid(R_WE, p_WE, carried=(0.0, 0.1))


def test_carried_extent_from_the_fingers_and_the_held_objects_track():
    R_WE = look_at([0, 0, 0], [0, 0, -1])  # E's +z points down
    p_WE = np.array([0.0, 0.0, 1.0])
    bottle = Ellipsoid(np.array([0.0, 0.0, 0.93]), np.eye(3), np.array([0.03, 0.03, 0.1]))
    half_width, length = carried_extent(R_WE, p_WE, [0.02, -0.02], bottle)
    assert half_width == pytest.approx(0.03) and length == pytest.approx(0.17)
    assert carried_extent(R_WE, p_WE, [0.04, -0.04], bottle) is None  # open: holds nothing
    assert carried_extent(R_WE, p_WE, [0.0, 0.0], bottle) is None  # closed on nothing
    assert carried_extent(R_WE, p_WE, [0.02, -0.02], bottle.translated([0.5, 0, 0])) is None
    assert carried_extent(R_WE, p_WE, [0.02, -0.02], None) is None


def _surface_points(ellipsoid, count=2000, seed=0):
    directions = np.random.default_rng(seed).normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return ellipsoid.center + (directions * ellipsoid.semi_axes) @ ellipsoid.rotation.T


def _one_camera_fits(truth):
    frames, masks = observe([("red", truth)], cameras=CAMERAS[:1])
    return {
        model: ObjectEllipsoidTracker(TrackerConfig(hidden_side=model))
        .initialize(frames, masks)
        .track("red")
        .ellipsoid
        for model in ("visible", "mirrored")
    }


def test_mirrored_hidden_side_encloses_the_far_side_one_camera_cannot_see():
    """One camera from the front and above sees the near half of a round object: the
    visible-only fit leaves about half of its surface out; the mirrored one encloses much more,
    centred nearer, without blowing up."""
    truth = RED[1]
    fits = _one_camera_fits(truth)
    surface = _surface_points(truth)
    enclosed = {model: e.contains(surface).mean() for model, e in fits.items()}
    error = {model: np.linalg.norm(e.center - truth.center) for model, e in fits.items()}
    assert enclosed["visible"] < 0.6
    assert enclosed["mirrored"] > enclosed["visible"] + 0.15
    assert error["mirrored"] < 0.5 * error["visible"]
    assert fits["mirrored"].volume < 1.4 * truth.volume


def test_mirroring_of_an_object_long_along_the_view_is_cautious():
    """Twice as deep along the view as wide: the nearer mid-plane estimate (a footprint as deep
    as wide) mirrors only the front, so the fit gains little and never loses."""
    truth = BLUE[1]  # 12 cm along the view, 6 cm across it
    fits = _one_camera_fits(truth)
    surface = _surface_points(truth)
    assert fits["mirrored"].contains(surface).mean() >= fits["visible"].contains(surface).mean()
    assert fits["mirrored"].volume == pytest.approx(fits["visible"].volume, rel=0.1)


def test_mirroring_skips_views_from_above_and_tiny_clouds():
    from knows_drake.perception.tracker import mirror_hidden_side

    points = _surface_points(RED[1])[:200]
    assert len(mirror_hidden_side(points, np.array([0.0, 0.01, 1.0]))) == 0  # nearly overhead
    assert len(mirror_hidden_side(points[:2], np.array([0.8, 0.0, 0.3]))) == 0
    front = points[points[:, 0] > 0]  # the half a camera on +x sees
    mirrored = mirror_hidden_side(front, np.array([0.8, 0.0, 0.3]))
    assert len(mirrored) and mirrored[:, 0].max() < 0.01  # behind the mid-plane, near x = 0
    # Points move horizontally only: their heights are the seen ones.
    assert set(np.round(mirrored[:, 2], 12)) <= set(np.round(front[:, 2], 12))
    with pytest.raises(ValueError, match="hidden_side must be one of"):
        TrackerConfig(hidden_side="guessed")


def test_a_near_cameras_many_points_do_not_outvote_a_far_cameras_view():
    """A close camera sees the middle of a 40 cm bar in ten thousand pixels, a far one all of
    it in a few hundred: outliers are judged per camera, so the far view's ends stay in."""
    bar = Ellipsoid(np.array([0.05, 0.0, 0.05]), np.eye(3), np.array([0.04, 0.2, 0.05]))
    cameras = (("far", np.array([0.9, 0.0, 0.6])), ("near", np.array([0.2, 0.0, 0.16])))
    frames, masks = observe([("red", bar)], cameras=cameras)
    counts = [masks[f.name].mask("red").sum() for f in frames]
    assert counts[1] > 10 * counts[0]
    fit = ObjectEllipsoidTracker().initialize(frames, masks).track("red").ellipsoid
    far_view = frames[0].back_project(masks["far"].mask("red"))
    assert np.ptp(far_view[:, 1]) > 0.38  # the whole bar, less its tips' last pixels
    assert fit.contains(far_view).all()  # pooled with the near view, its ends fell out
