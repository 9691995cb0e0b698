"""ObjectEllipsoidTracker: per-object ellipsoids fitted once, then moved with their centroids.

At t = 0 (`initialize`) each object's masked depth from every camera is back-projected into
world points, outliers are rejected per camera (distance from that camera's median beyond a
robust spread: a near camera's many points of one part must not outvote a far camera's view of
the whole), and the minimum-volume enclosing ellipsoid of all cameras' points is fitted (hull
vertices, Drake's exact solver, an affine-ball fallback for flat clouds;
knows_drake.geometry.fitting). The shapes stay fixed for the episode. The cameras see only the
near sides, so that ellipsoid can leave the far side out; with `hidden_side="mirrored"` each
camera's points are first completed by their mirror image behind the object's estimated
vertical mid-plane (`mirror_hidden_side`).

Each later step (`update`) recomputes only each object's centroid. Per camera, the pixels of the
object's mask inside a gate (its ellipsoid inflated by how far it can move in one step) give a
visible-surface centroid m. A camera sees only the object's near side, so m sits in front of the
centre; the offset is calibrated per camera when the object is first seen there, as a part along
the viewing ray u, scaled with the ellipsoid's extent along u (for an ellipsoid seen from afar,
the visible-surface centroid lies 2/3 of the way from the centre to the surface along u), plus a
fixed lateral part. Static cameras and static objects thus reproduce the t = 0 centre exactly;
the moving wrist camera gets the ray model. The cameras' estimates are averaged, weighted by
their pixel counts.

A camera counts as seeing the object when its accepted pixels reach `min_visible_fraction` of
the count expected from its reference (scaled by the squared depth ratio, so an approaching wrist
camera expects more). When no camera sees it (the arm occludes it, or a frame was dropped), the
track is frozen at its last position with zero velocity and a reason.

Identity swaps: when most of a label's pixels fall outside its track's gate, the label may now
belong to another object. Tracks and labels are then re-associated by minimum total cost, the
Bhattacharyya distance between HSV histograms (recorded at t = 0) plus a small distance term
(`position_weight`, per metre), which decides between objects of equal colour. An object whose
label still matches but which is now elsewhere (knocked away) is re-acquired there.

Velocity: the least-squares slope of the last `velocity_window` tracked centres.

State is immutable (`TrackerState`), so a Drake system can keep it in its Context; `update` with
the state's own time returns the state unchanged (an output and an update at the same tick see
one result).
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from knows_drake.cbf import Obstacle
from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid
from knows_drake.perception.color import bhattacharyya_distance, hsv_histogram
from knows_drake.perception.depth import gated_label_sums
from knows_drake.perception.frames import CameraFrame
from knows_drake.perception.masks import ObjectMasks

logger = logging.getLogger(__name__)

VISIBLE_SURFACE_DEPTH = 2.0 / 3.0  # of the extent along the ray: the default ray-model factor
HIDDEN_SIDE_MODELS = ("visible", "mirrored")
# A camera looking down more steeply than this (degrees below the horizon) sees the top, not a
# side: its points are not mirrored (the hidden part is the bottom, on the table).
MIRROR_MAX_ELEVATION_DEG = 60.0
EDGE_BAND = 0.1  # of an object's width across the view: its silhouette edges' points


@dataclass
class TrackerConfig:
    """Tracker parameters (YAML-loadable: pydrake.common.yaml.yaml_load_typed)."""

    min_pixels: int = 12  # fewer accepted pixels: that camera does not see the object
    min_points_to_fit: int = 30  # fused points needed at t = 0 to fit an ellipsoid
    outlier_spread: float = 4.0  # reject points beyond median + this x 1.4826 MAD of distance
    padding: float = 0.005  # m added to each fitted semi-axis (depth sees only near sides)
    min_semi_axis: float = 0.01  # m: no ellipsoid handed to the filter is thinner than 2 cm
    min_visible_fraction: float = 0.4  # of the expected pixel count, to count as seen
    gate_margin: float = 0.06  # m: how far an object may move between two steps
    swap_rejected_fraction: float = 0.5  # mask pixels outside the gate that trigger a check
    swap_improvement: float = 0.05  # total cost a re-association must save
    position_weight: float = 0.5  # association cost per metre of distance
    velocity_window: int = 5  # tracked centres in the velocity fit
    # The far side the cameras cannot see (HIDDEN_SIDE_MODELS): "visible" fits the visible
    # points alone; "mirrored" adds their mirror image behind the object's mid-plane first.
    hidden_side: str = "visible"

    def __post_init__(self):
        if self.hidden_side not in HIDDEN_SIDE_MODELS:
            raise ValueError(
                f"TrackerConfig.hidden_side must be one of {HIDDEN_SIDE_MODELS}, got "
                f"{self.hidden_side!r}"
            )
        for name in ("min_pixels", "min_points_to_fit", "velocity_window"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrackerConfig.{name} must be at least 1")
        for name in ("padding", "gate_margin", "position_weight", "swap_improvement"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrackerConfig.{name} must be non-negative")
        if not self.min_semi_axis > 0 or not self.outlier_spread > 0:
            raise ValueError("TrackerConfig.min_semi_axis and outlier_spread must be positive")
        if not 0 < self.min_visible_fraction <= 1 or not 0 < self.swap_rejected_fraction <= 1:
            raise ValueError("TrackerConfig fractions must lie in (0, 1]")


class TrackStatus(enum.Enum):
    TRACKED = "tracked"  # centre measured this step
    FROZEN = "frozen"  # no camera sees it now (occluded, dropped frame): last position kept
    NOT_VISIBLE = "not_visible"  # no camera saw it at t = 0: no ellipsoid
    TOO_FEW_POINTS = "too_few_points"  # seen at t = 0, but too few valid points to fit: none


@dataclass(frozen=True)
class CameraReference:
    """How one camera saw the object when it was calibrated there."""

    pixels: float  # accepted pixel count
    depth: float  # the centre's z in the camera frame, m
    ray_factor: float  # (c - m) . u over the ellipsoid's extent along u
    lateral: tuple[float, float, float]  # (c - m) minus its part along u, m


@dataclass(frozen=True, eq=False)
class TrackedObject:
    """One object's track: what the filter and the target estimator read.

    `ellipsoid` is None only for NOT_VISIBLE and TOO_FEW_POINTS tracks (never a degenerate
    one); `velocity` is zero unless TRACKED.
    """

    label: str
    status: TrackStatus
    ellipsoid: Ellipsoid | None
    velocity: np.ndarray
    reason: str = ""
    last_seen: float = float("nan")  # time of the last measurement
    mask_label: str | None = None  # the segmenter's label mapped to this track (None: label)
    references: Mapping[str, CameraReference] = field(default_factory=dict)
    histogram: np.ndarray | None = None
    history: tuple[tuple[float, tuple[float, float, float]], ...] = ()
    provisional: bool = False  # fitted while cut by every image border: refit once in full view

    def __post_init__(self):
        velocity = np.array(self.velocity, dtype=float).reshape(3)
        velocity.flags.writeable = False
        object.__setattr__(self, "velocity", velocity)
        if self.mask_label is None:
            object.__setattr__(self, "mask_label", self.label)

    @property
    def visible(self) -> bool:
        return self.status is TrackStatus.TRACKED

    @property
    def has_ellipsoid(self) -> bool:
        return self.ellipsoid is not None

    @property
    def center(self) -> np.ndarray | None:
        return None if self.ellipsoid is None else self.ellipsoid.center


@dataclass(frozen=True, eq=False)
class TrackerState:
    """All tracks at one time. Immutable, so copies (Drake copies abstract state on every
    update) share it."""

    time: float
    tracks: tuple[TrackedObject, ...]

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def track(self, label: str) -> TrackedObject:
        for track in self.tracks:
            if track.label == label:
                return track
        raise KeyError(f"no track {label!r}; tracks: {[t.label for t in self.tracks]}")

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(track.label for track in self.tracks)


def _replaced(track: TrackedObject, **changes) -> TrackedObject:
    """dataclasses.replace without re-running __post_init__ (the tracker copies every track
    every step): only `velocity` needs freezing, and it is frozen here."""
    copy = object.__new__(TrackedObject)
    copy.__dict__.update(track.__dict__)
    if "velocity" in changes:
        velocity = np.array(changes["velocity"], dtype=float).reshape(3)
        velocity.flags.writeable = False
        changes["velocity"] = velocity
    copy.__dict__.update(changes)  # a cached gate stays valid: _gate checks the shape
    return copy


def obstacles_from_tracks(tracks: Sequence[TrackedObject], exclude=()) -> tuple[Obstacle, ...]:
    """The filter's obstacles: every track with an ellipsoid whose label is not excluded."""
    excluded = set(exclude)
    return tuple(
        Obstacle(track.label, track.ellipsoid, track.velocity)
        for track in tracks
        if track.ellipsoid is not None and track.label not in excluded
    )


def _gate(track: TrackedObject, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The centre and map M of the track's gate {p : |M (p - c)| <= 1}: its ellipsoid grown by
    `margin`. M depends only on the (fixed) shape, so it is cached on the track."""
    ellipsoid = track.ellipsoid
    cached = track.__dict__.get("_gate")
    if cached is None or cached[0] != margin or cached[1] is not ellipsoid.rotation:
        cached = (
            margin,
            ellipsoid.rotation,
            (ellipsoid.rotation / (ellipsoid.semi_axes + margin)).T,
        )
        track.__dict__["_gate"] = cached  # a cache, not state: frozen dataclass left as it is
    return ellipsoid.center, cached[2]


def mirror_hidden_side(points_W: np.ndarray, p_WC: np.ndarray, pixel_m: float = 0.0) -> np.ndarray:
    """The mirror images of one camera's points of an object behind its vertical mid-plane.

    Seen from the side, an upright object shows its near half. Two estimates place its
    mid-plane along the camera's horizontal viewing direction u: half its width across u behind
    its nearest point (a footprint as deep as wide; too deep for objects long across the view),
    and the far end (90th percentile of depth along u) of the points near either silhouette
    edge, within EDGE_BAND of the width, where a symmetric object's widest points lie on the
    plane (too deep where the top or inside is seen). The nearer of the two is used, and each
    point in front of it is mirrored through it. The width is the points' plus one pixel's
    footprint `pixel_m` (pixel centres lie half a pixel inside the silhouette). Points already
    behind the plane, a camera looking down more steeply than MIRROR_MAX_ELEVATION_DEG, or
    fewer than 3 points give nothing. (The tracker hands it the points its outlier rejection
    kept.)
    """
    points_W = np.asarray(points_W, dtype=float)
    if len(points_W) < 3:
        return np.empty((0, 3))
    ray = points_W.mean(axis=0) - np.asarray(p_WC, dtype=float)
    horizontal = np.hypot(ray[0], ray[1])
    if np.degrees(np.arctan2(-ray[2], horizontal)) > MIRROR_MAX_ELEVATION_DEG:
        return np.empty((0, 3))
    u = np.array([ray[0], ray[1], 0.0]) / horizontal
    depth = points_W @ u
    across = points_W @ np.array([-u[1], u[0], 0.0])
    width = np.ptp(across) + pixel_m
    band = max(EDGE_BAND * width, pixel_m)
    left = depth[across <= across.min() + band]
    right = depth[across >= across.max() - band]
    mid = min(depth.min() + 0.5 * width, 0.5 * (np.percentile(left, 90) + np.percentile(right, 90)))
    front = depth < mid
    return points_W[front] + np.outer(2 * (mid - depth[front]), u)


def _extent_along(ellipsoid: Ellipsoid, u: np.ndarray) -> float:
    """Distance from the centre to the surface along unit u: 1 / sqrt(u^T Q^-1 u)."""
    local = ellipsoid.rotation.T @ u / ellipsoid.semi_axes
    return float(1.0 / np.sqrt(local @ local))


def _camera_depth(frame: CameraFrame, p_W: np.ndarray) -> float:
    return float((frame.R_WC.T @ (p_W - frame.p_WC))[2])


def _calibrate(frame, ellipsoid, count, centroid) -> CameraReference:
    u = centroid - frame.p_WC
    u /= np.linalg.norm(u)
    r = ellipsoid.center - centroid
    along = float(r @ u)
    return CameraReference(
        pixels=float(count),
        depth=_camera_depth(frame, ellipsoid.center),
        ray_factor=along / _extent_along(ellipsoid, u),
        lateral=tuple(float(x) for x in r - along * u),
    )


def _velocity(history) -> np.ndarray:
    """Least-squares slope of the centres over time (a handful of samples: plain floats)."""
    n = len(history)
    if n < 2:
        return np.zeros(3)
    mean_t = sum(t for t, _ in history) / n
    dts = [t - mean_t for t, _ in history]
    denominator = sum(dt * dt for dt in dts)
    if denominator <= 0:
        return np.zeros(3)
    # sum(dt) = 0: no need to centre the positions.
    return (
        np.array(
            [sum(dt * c[k] for dt, (_, c) in zip(dts, history, strict=True)) for k in range(3)]
        )
        / denominator
    )


class ObjectEllipsoidTracker:
    """Fits object ellipsoids at t = 0 and tracks their centres (see the module docstring).

    Inputs each step: the camera frames, and per camera the segmenter's ObjectMasks. A camera
    missing from either (a dropped frame) is skipped that step.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()

    # ------------------------------------------------------------------ t = 0

    def initialize(
        self,
        frames: Sequence[CameraFrame],
        masks: Mapping[str, ObjectMasks],
        time: float = 0.0,
        labels: Sequence[str] | None = None,
    ) -> TrackerState:
        """Fits one ellipsoid per label (by default every label any camera's masks name)."""
        frames = [frame for frame in frames if frame.name in masks]
        if labels is None:
            labels = list(dict.fromkeys(label for f in frames for label in masks[f.name].labels))
        tracks = []
        for label in labels:
            ellipsoid, histogram, truncated, failure = self._fit(frames, masks, label)
            if ellipsoid is None:
                tracks.append(self._unfitted(label, *failure))
                continue
            tracks.append(
                TrackedObject(
                    label=label,
                    status=TrackStatus.TRACKED,
                    ellipsoid=ellipsoid,
                    velocity=np.zeros(3),
                    last_seen=time,
                    histogram=histogram,
                    history=((time, tuple(ellipsoid.center)),),
                    provisional=truncated,
                )
            )
        return self._calibrated(TrackerState(time, tuple(tracks)), frames, masks)

    def _fit(self, frames, masks, mask_label):
        """(ellipsoid, histogram, cut by the border in every camera, (status, reason) if no
        ellipsoid) from the label's masked depth in all frames."""
        config = self.config
        clouds, seen_by, colours, pixels, truncated = [], [], [], 0, True
        for frame in frames:
            if frame.name not in masks:
                continue
            mask = masks[frame.name].mask(mask_label)
            count = int(mask.sum())
            if count == 0:
                continue
            pixels += count
            clouds.append(frame.back_project(mask))
            seen_by.append(frame)
            if frame.rgb is not None:
                colours.append(frame.rgb[mask])
            truncated &= bool(
                mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
            )
        histogram = hsv_histogram(np.concatenate(colours)) if colours else None
        if pixels == 0:
            return None, histogram, False, (TrackStatus.NOT_VISIBLE, "no camera sees it")
        # Each camera's cloud against its own median: a near camera's many points of one part
        # of the object would otherwise make a far camera's view of the rest look like outliers.
        clouds = [points[self._inliers(points)] for points in clouds]
        cloud = np.concatenate(clouds)
        if len(cloud) < config.min_points_to_fit:
            reason = (
                f"{len(cloud)} valid depth points (of {pixels} mask pixels); "
                f"{config.min_points_to_fit} needed"
            )
            return None, histogram, truncated, (TrackStatus.TOO_FEW_POINTS, reason)
        if config.hidden_side == "mirrored":
            mirrored = [cloud]
            for points, frame in zip(clouds, seen_by, strict=True):
                if len(points) >= 3:  # one pixel's footprint at the points' distance
                    pixel = np.linalg.norm(points.mean(axis=0) - frame.p_WC) / frame.K[0, 0]
                    mirrored.append(mirror_hidden_side(points, frame.p_WC, pixel))
            cloud = np.concatenate(mirrored)
        fit = fit_enclosing_ellipsoid(cloud, min_semi_axis=config.min_semi_axis)
        ellipsoid = Ellipsoid(fit.center, fit.rotation, fit.semi_axes + config.padding)
        return ellipsoid, histogram, truncated, None

    def _calibrated(self, state, frames, masks, only=None) -> TrackerState:
        """Per-camera references, measured exactly as later steps will measure."""
        measured = self._measure(state, frames, masks)
        tracks = list(state.tracks)
        for index, track in enumerate(tracks):
            if track.ellipsoid is None or (only is not None and index not in only):
                continue
            references = {
                frame.name: _calibrate(frame, track.ellipsoid, count, centroid)
                for frame, count, centroid, _ in measured[index]
                if centroid is not None
            }
            tracks[index] = replace(track, references=references)
        return TrackerState(state.time, tuple(tracks))

    def _unfitted(self, label, status, reason) -> TrackedObject:
        logger.info("track %s: %s (%s)", label, status.value, reason)
        return TrackedObject(label, status, None, np.zeros(3), reason)

    def _inliers(self, cloud: np.ndarray) -> np.ndarray:
        """Which points lie within the robust spread of the cloud's median (a boolean mask)."""
        if len(cloud) < 4:
            return np.ones(len(cloud), dtype=bool)
        distance = np.linalg.norm(cloud - np.median(cloud, axis=0), axis=1)
        median = np.median(distance)
        spread = 1.4826 * np.median(np.abs(distance - median))
        return distance <= median + self.config.outlier_spread * max(spread, 1e-3)

    # ------------------------------------------------------------------ every step

    def step(self, state, frames, masks, time: float) -> TrackerState:
        """`initialize` when `state` is None, else `update`."""
        if state is None:
            return self.initialize(frames, masks, time)
        return self.update(state, frames, masks, time)

    def _measure(self, state, frames, masks, gated=True, mask_labels=None):
        """Per track: [(frame, accepted count, centroid, rejected fraction)] for each camera
        whose mask of the track's label has accepted pixels."""
        mask_labels = mask_labels or [track.mask_label for track in state.tracks]
        results = [[] for _ in state.tracks]
        for frame in frames:
            frame_masks = masks.get(frame.name)
            if frame_masks is None:
                continue
            n = len(frame_masks.labels)
            centres, maps = np.zeros((n, 3)), np.zeros((n, 3, 3))
            use_gate = np.zeros(n, dtype=bool)
            owner = {}
            for index, (track, mask_label) in enumerate(
                zip(state.tracks, mask_labels, strict=True)
            ):
                if track.ellipsoid is None or mask_label not in frame_masks.labels:
                    continue
                label_index = frame_masks.labels.index(mask_label)
                owner[label_index] = index
                if gated:
                    centres[label_index], maps[label_index] = _gate(track, self.config.gate_margin)
                    use_gate[label_index] = True
            if not owner:
                continue
            sums = gated_label_sums(frame, frame_masks.label_image, n, centres, maps, use_gate)
            for label_index, index in owner.items():
                count, rejected = sums[label_index, 0], sums[label_index, 4]
                if count + rejected == 0:
                    continue
                centroid = sums[label_index, 1:4] / count if count else None
                results[index].append((frame, count, centroid, rejected / (count + rejected)))
        return results

    def update(self, state: TrackerState, frames, masks, time: float) -> TrackerState:
        if not np.isfinite(time):
            raise ValueError(f"tracker time must be finite, got {time}")
        if time == state.time:
            return state
        config = self.config
        frames = list(frames)
        measured = self._measure(state, frames, masks)
        suspects = [
            index
            for index, per_camera in enumerate(measured)
            if per_camera
            and all(fraction > config.swap_rejected_fraction for *_, fraction in per_camera)
        ]
        mask_labels = [track.mask_label for track in state.tracks]
        reasons = {}
        if suspects:
            mask_labels, reasons = self._reassociate(state, frames, masks, mask_labels)
            measured = self._measure(state, frames, masks, mask_labels=mask_labels)
        for index, track in enumerate(state.tracks):
            per_camera = measured[index]
            if track.ellipsoid is None or not per_camera:
                continue
            if all(fraction > config.swap_rejected_fraction for *_, fraction in per_camera):
                # Still outside the gate after re-association: the object itself moved (was
                # knocked away); re-acquire it where its mask is.
                ungated = self._measure(
                    TrackerState(state.time, (track,)),
                    frames,
                    masks,
                    gated=False,
                    mask_labels=[mask_labels[index]],
                )[0]
                measured[index] = [entry for entry in ungated if entry[2] is not None]
                reasons.setdefault(index, "re-acquired away from its last position")
        centres, seen_by = self._estimate_centres(state, measured)
        tracks = []
        for index, track in enumerate(state.tracks):
            if track.ellipsoid is None:
                tracks.append(track)
                continue
            tracks.append(
                self._updated(
                    track,
                    frames,
                    measured[index],
                    centres[index],
                    seen_by[index],
                    mask_labels[index],
                    time,
                    reasons.get(index, ""),
                )
            )
        refitted = set()
        in_full_view = set()  # mask labels some camera sees whole (off every border)
        if any(track.provisional for track in tracks):
            for frame in frames:
                if frame.name in masks:
                    frame_masks = masks[frame.name]
                    image = frame_masks.label_image
                    strip = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
                    counts = np.bincount(image.ravel() + 1, minlength=len(frame_masks.labels) + 1)
                    cut = set(np.unique(strip).tolist())
                    in_full_view |= {
                        label
                        for i, label in enumerate(frame_masks.labels)
                        if i not in cut and counts[i + 1] >= config.min_points_to_fit
                    }
        for index, track in enumerate(tracks):
            if (
                track.provisional
                and track.status is TrackStatus.TRACKED
                and track.mask_label in in_full_view
            ):
                ellipsoid, histogram, _, _ = self._fit(frames, masks, track.mask_label)
                if ellipsoid is not None:
                    history = ((time, tuple(ellipsoid.center)),)
                    tracks[index] = replace(
                        track,
                        ellipsoid=ellipsoid,
                        histogram=histogram if histogram is not None else track.histogram,
                        history=history,
                        provisional=False,
                        reason="shape refitted: now fully in view",
                    )
                    refitted.add(index)
        state = TrackerState(time, tuple(tracks))
        return self._calibrated(state, frames, masks, only=refitted) if refitted else state

    def _estimate_centres(self, state, measured):
        """Per track: the fused centre estimate (None if no camera sees it) and the cameras that
        saw it [(frame, count, centroid, reference)]; all (track, camera) pairs at once."""
        config = self.config
        entries = [
            (index, frame, count, centroid, state.tracks[index].references.get(frame.name))
            for index, per_camera in enumerate(measured)
            if state.tracks[index].ellipsoid is not None
            for frame, count, centroid, _ in per_camera
            if centroid is not None and count >= config.min_pixels
        ]
        centres = [None] * len(state.tracks)
        seen_by = [[] for _ in state.tracks]
        if not entries:
            return centres, seen_by
        index = np.array([e[0] for e in entries])
        count = np.array([e[2] for e in entries], dtype=float)
        m = np.array([e[3] for e in entries])
        p_WC = np.array([e[1].p_WC for e in entries])
        axis = np.array([e[1].R_WC[:, 2] for e in entries])
        has_reference = np.array([e[4] is not None for e in entries])
        reference = np.array(
            [
                (r.pixels, r.depth, r.ray_factor, *r.lateral)
                if r is not None
                else (0.0, 1.0, VISIBLE_SURFACE_DEPTH, 0.0, 0.0, 0.0)
                for *_, r in entries
            ]
        )
        ellipsoids = [state.tracks[i].ellipsoid for i in index]
        centre_now = np.array([e.center for e in ellipsoids])
        scaled_axes = np.array([e.rotation / e.semi_axes for e in ellipsoids])  # R / a
        # Visible enough: the reference count scaled by the squared depth ratio.
        depth_now = np.maximum(np.einsum("ij,ij->i", centre_now - p_WC, axis), 1e-3)
        expected = reference[:, 0] * (reference[:, 1] / depth_now) ** 2
        visible = ~has_reference | (count >= config.min_visible_fraction * expected)
        # Centre from the visible-surface centroid along the viewing ray (module docstring).
        u = m - p_WC
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        local = np.einsum("ij,ijk->ik", u, scaled_axes)
        extent = 1.0 / np.linalg.norm(local, axis=1)
        estimate = m + (reference[:, 2] * extent)[:, None] * u + reference[:, 3:]
        weight = np.where(visible, count, 0.0)
        total = np.bincount(index, weight, minlength=len(state.tracks))
        sums = np.stack(
            [np.bincount(index, weight * estimate[:, k], len(state.tracks)) for k in range(3)], 1
        )
        for row, (i, frame, n, centroid, ref) in enumerate(entries):
            if visible[row]:
                seen_by[i].append((frame, n, centroid, ref))
        for i in np.nonzero(total > 0)[0]:
            centres[i] = sums[i] / total[i]
        return centres, seen_by

    def _updated(
        self, track, frames, per_camera, centre, seen_by, mask_label, time, note
    ) -> TrackedObject:
        config = self.config
        if centre is None:
            seen = {frame.name for frame, *_ in per_camera}
            reason = (
                "no frames"
                if not frames
                else "partly hidden in every camera"
                if seen
                else "no camera sees it"
            )
            return _replaced(
                track,
                status=TrackStatus.FROZEN,
                velocity=np.zeros(3),
                reason=f"frozen: {reason}",
                mask_label=mask_label,
            )
        ellipsoid = track.ellipsoid.moved_to(centre)
        references = track.references
        if len(seen_by) > 1 and any(ref is None for *_, ref in seen_by):
            references = dict(references)  # first sight in a camera: calibrate it there
            for frame, count, centroid, reference in seen_by:
                if reference is None:
                    references[frame.name] = _calibrate(frame, ellipsoid, count, centroid)
        history = (*track.history, (time, tuple(centre.tolist())))[-config.velocity_window :]
        return _replaced(
            track,
            status=TrackStatus.TRACKED,
            ellipsoid=ellipsoid,
            velocity=_velocity(history),
            reason=note,
            last_seen=time,
            mask_label=mask_label,
            references=references,
            history=history,
        )

    def _reassociate(self, state, frames, masks, mask_labels):
        """Assigns the segmenter's labels to tracks by colour and distance (Hungarian)."""
        from scipy.optimize import linear_sum_assignment  # lazy: scipy.optimize takes ~0.8 s

        candidates = list(
            dict.fromkeys(
                label
                for frame in frames
                if frame.name in masks
                for label in masks[frame.name].labels
            )
        )
        fitted = [i for i, track in enumerate(state.tracks) if track.ellipsoid is not None]
        if not candidates or not fitted:
            return mask_labels, {}
        # Where each candidate label's pixels are (ungated) and what colour they have.
        probe = TrackerState(
            state.time,
            tuple(replace(state.tracks[fitted[0]], mask_label=label) for label in candidates),
        )
        located = self._measure(probe, frames, masks, gated=False, mask_labels=candidates)
        positions, histograms = [], []
        for label, per_camera in zip(candidates, located, strict=True):
            points = [
                (count, centroid) for _, count, centroid, _ in per_camera if centroid is not None
            ]
            positions.append(
                np.average([c for _, c in points], axis=0, weights=[n for n, _ in points])
                if points
                else None
            )
            colours = [
                frame.rgb[masks[frame.name].mask(label)]
                for frame in frames
                if frame.rgb is not None and frame.name in masks
            ]
            histograms.append(hsv_histogram(np.concatenate(colours)) if colours else None)
        cost = np.full((len(fitted), len(candidates)), 10.0)
        for row, index in enumerate(fitted):
            track = state.tracks[index]
            for column in range(len(candidates)):
                if positions[column] is None:
                    continue
                colour = (
                    bhattacharyya_distance(track.histogram, histograms[column])
                    if track.histogram is not None and histograms[column] is not None
                    else 0.5
                )
                distance = float(np.linalg.norm(positions[column] - track.ellipsoid.center))
                cost[row, column] = colour + self.config.position_weight * distance
        rows, columns = linear_sum_assignment(cost)
        current = sum(
            cost[row, candidates.index(mask_labels[index])]
            if mask_labels[index] in candidates
            else 10.0
            for row, index in enumerate(fitted)
        )
        proposed = float(cost[rows, columns].sum()) + 10.0 * (len(fitted) - len(rows))
        if current - proposed <= self.config.swap_improvement:
            return mask_labels, {}
        new_labels = list(mask_labels)
        reasons = {}
        assigned = {}
        for row, column in zip(rows, columns, strict=True):
            if cost[row, column] < 10.0:
                assigned[fitted[row]] = candidates[column]
        for index in fitted:
            label = assigned.get(index)
            if label is None:  # no label left for it: it matches nothing until one reappears
                label = mask_labels[index] if mask_labels[index] not in assigned.values() else ""
            if label != mask_labels[index]:
                new_labels[index] = label
                reasons[index] = f"re-associated with mask label {label!r}"
                logger.info("track %s: %s", state.tracks[index].label, reasons[index])
        return new_labels, reasons
