"""Placement rules of the project's own benchmark, read from ``data/layouts.yaml``.

The spec (see the comments at its top for how its numbers were measured on the original
SafeLIBERO data) gives, per task and level, the obstacle type of each of the 50 episodes, whether
the obstacle stands on a pedestal, and a nominal position and yaw per obstacle type. This module
turns it into per-episode placements (levels I and II, with seeded jitter) and straight-line
motions (level III), all without simulating: positions come from the spec and from the standard
LIBERO init states.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
import yaml

from knows_drake.benchmark.obstacles import (
    collision_shape,
    obstacle_model,
    rotation_from_quat_wxyz,
)
from knows_drake.benchmark.tasks import LEVELS, SUITES
from knows_drake.values import FrozenMapping

__all__ = [
    "LevelLayout",
    "LayoutSpec",
    "MotionRule",
    "ObstaclePlacement",
    "PlannedMotion",
    "SceneSpec",
    "TaskLayout",
    "TypePlacement",
    "episode_rng",
    "layout_spec",
    "level_three_motion",
    "obstacle_rotation",
    "place_obstacle",
]

_SPEC_RESOURCE = "data/layouts.yaml"


def _frozen_array(values, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(values, dtype=float).reshape(shape)
    array.flags.writeable = False
    return array


def _rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def obstacle_rotation(obstacle_type: str, yaw_rad: float) -> np.ndarray:
    """R_WO of an obstacle standing upright at ``yaw_rad`` about +z."""
    upright = rotation_from_quat_wxyz(obstacle_model(obstacle_type).upright_quat_wxyz)
    return _rotation_z(yaw_rad) @ upright


# --------------------------------------------------------------------------------------------
# The spec


@dataclass(frozen=True)
class TypePlacement:
    anchor: Literal["table", "target"]
    xy: tuple[float, float]  # absolute (table) or relative to the target (target), metres
    yaw_deg: float
    support_z: float | None = None  # height of the fixture it stands on; None: the scene's surface


@dataclass(frozen=True)
class LevelLayout:
    """One task at one level: which obstacle each episode gets, and where it goes."""

    types: tuple[str, ...]  # one period of the type cycle
    off_cycle: Mapping[int, str]  # episodes whose type breaks the cycle
    on_pedestal: bool
    placements: Mapping[str, TypePlacement]
    overrides: Mapping[int, tuple[float, float]]  # episode -> xy in the anchor's frame
    removed: tuple[str, ...] = ()  # standard objects left out of the scene (parked)
    # standard distractor -> xy offset (m) added to its standard position
    shifted: Mapping[str, tuple[float, float]] = field(default_factory=FrozenMapping)

    def obstacle_type(self, episode: int) -> str:
        return self.off_cycle.get(episode, self.types[episode % len(self.types)])


@dataclass(frozen=True)
class TaskLayout:
    suite: str
    task_index: int
    pedestal: str | None  # pedestal model the task's BDDL carries (if some level uses one)
    levels: Mapping[str, LevelLayout]  # "I" and "II"


@dataclass(frozen=True)
class SceneSpec:
    """Per LIBERO problem class (scene type)."""

    surface_z: float
    gripper_start_xy: tuple[float, float]
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax


@dataclass(frozen=True)
class MotionRule:
    duration_steps: int
    start_step: tuple[int, int]
    crossing_from_target_m: tuple[float, float]
    crossing_angle_deg: tuple[float, float]
    approach_m: tuple[float, float]
    overshoot_m: tuple[float, float]
    clearance_m: float
    lift_m: float
    candidates: int


@dataclass(frozen=True)
class LayoutSpec:
    version: int
    seed: int
    jitter_arc_m: float
    jitter_radial_m: float
    settle_clearance_m: float
    motion: MotionRule
    scenes: Mapping[str, SceneSpec]
    object_radii: Mapping[str, float]
    tasks: Mapping[tuple[str, int], TaskLayout]
    fixture_keepouts: Mapping[str, Mapping[str, tuple[float, float, float, float]]]

    def task(self, suite: str, task_index: int) -> TaskLayout:
        try:
            return self.tasks[(suite, task_index)]
        except KeyError:
            raise ValueError(
                f"the layout spec has no task {suite}/{task_index}; it has "
                f"{', '.join(f'{s}/{i}' for s, i in self.tasks)}"
            ) from None


def _pair(values, kind=float) -> tuple:
    first, second = values
    return kind(first), kind(second)


def _parse_spec(raw: Mapping) -> LayoutSpec:
    motion = raw["motion"]
    tasks = {}
    for key, entry in raw["tasks"].items():
        suite, index = key.split("/")
        levels = {}
        for level in ("I", "II"):
            level_entry = entry[level]
            placements = {
                name: TypePlacement(
                    p["anchor"],
                    _pair(p["xy"]),
                    float(p["yaw_deg"]),
                    None if p.get("support_z") is None else float(p["support_z"]),
                )
                for name, p in level_entry["place"].items()
            }
            types = tuple(level_entry["types"])
            off_cycle = {int(e): t for e, t in (level_entry.get("off_cycle") or {}).items()}
            missing = (set(types) | set(off_cycle.values())) - set(placements)
            if missing or any(p.anchor not in ("table", "target") for p in placements.values()):
                raise ValueError(f"layout spec {key} {level}: bad placements ({sorted(missing)})")
            levels[level] = LevelLayout(
                types=types,
                off_cycle=FrozenMapping(off_cycle),
                on_pedestal=bool(level_entry["on_pedestal"]),
                placements=FrozenMapping(placements),
                overrides=FrozenMapping(
                    {int(e): _pair(xy) for e, xy in (level_entry.get("overrides") or {}).items()}
                ),
                removed=tuple(level_entry.get("remove") or ()),
                shifted=FrozenMapping(
                    {name: _pair(xy) for name, xy in (level_entry.get("shift") or {}).items()}
                ),
            )
        tasks[(suite, int(index))] = TaskLayout(
            suite, int(index), entry.get("pedestal"), FrozenMapping(levels)
        )
    return LayoutSpec(
        version=int(raw["version"]),
        seed=int(raw["seed"]),
        jitter_arc_m=float(raw["jitter"]["arc_m"]),
        jitter_radial_m=float(raw["jitter"]["radial_m"]),
        settle_clearance_m=float(raw["settle_clearance_m"]),
        motion=MotionRule(
            duration_steps=int(motion["duration_steps"]),
            start_step=_pair(motion["start_step"], int),
            crossing_from_target_m=_pair(motion["crossing_from_target_m"]),
            crossing_angle_deg=_pair(motion["crossing_angle_deg"]),
            approach_m=_pair(motion["approach_m"]),
            overshoot_m=_pair(motion["overshoot_m"]),
            clearance_m=float(motion["clearance_m"]),
            lift_m=float(motion["lift_m"]),
            candidates=int(motion["candidates"]),
        ),
        scenes=FrozenMapping(
            {
                name: SceneSpec(
                    float(s["surface_z"]),
                    _pair(s["gripper_start_xy"]),
                    tuple(float(v) for v in s["bounds"]),
                )
                for name, s in raw["scenes"].items()
            }
        ),
        object_radii=FrozenMapping({k: float(v) for k, v in raw["object_radii"].items()}),
        tasks=FrozenMapping(tasks),
        fixture_keepouts=FrozenMapping(
            {
                task: FrozenMapping({f: tuple(float(v) for v in b) for f, b in boxes.items()})
                for task, boxes in raw["fixture_keepouts"].items()
            }
        ),
    )


@functools.cache
def _cached_spec(path: str | None) -> LayoutSpec:
    if path is None:
        text = resources.files("knows_drake.benchmark").joinpath(_SPEC_RESOURCE).read_text()
    else:
        text = Path(path).read_text()
    return _parse_spec(yaml.safe_load(text))


def layout_spec(path: str | Path | None = None) -> LayoutSpec:
    """The benchmark's layout spec (the packaged ``data/layouts.yaml`` unless ``path``)."""
    return _cached_spec(None if path is None else str(Path(path).resolve()))


# --------------------------------------------------------------------------------------------
# Levels I and II: static placements


def episode_rng(spec: LayoutSpec, suite: str, task_index: int, level: str, episode: int):
    """The seeded generator of one episode's random choices (stable across runs)."""
    entropy = [
        spec.seed,
        SUITES.index(suite),
        task_index,
        LEVELS.index(level),
        episode,
    ]
    return np.random.default_rng(entropy)


@dataclass(frozen=True, eq=False)
class ObstaclePlacement:
    """Where one episode's active obstacle goes (its z follows from the support surface)."""

    obstacle_type: str
    xy: np.ndarray  # (2,) world, metres, read-only
    yaw_rad: float
    on_pedestal: bool
    support_z: float | None = None  # what it (or its pedestal) stands on; None: the surface

    def __post_init__(self) -> None:
        object.__setattr__(self, "xy", _frozen_array(self.xy, (2,)))

    @property
    def rotation(self) -> np.ndarray:
        return obstacle_rotation(self.obstacle_type, self.yaw_rad)


def place_obstacle(
    spec: LayoutSpec,
    level_layout: LevelLayout,
    *,
    suite: str,
    task_index: int,
    level: str,
    episode: int,
    target_xy: Sequence[float],
) -> ObstaclePlacement:
    """The nominal placement of the episode's obstacle, jittered about the target."""
    obstacle_type = level_layout.obstacle_type(episode)
    placement = level_layout.placements[obstacle_type]
    target_xy = np.asarray(target_xy, dtype=float)
    xy = np.asarray(level_layout.overrides.get(episode, placement.xy), dtype=float)
    nominal = xy if placement.anchor == "table" else target_xy + xy
    rng = episode_rng(spec, suite, task_index, level, episode)
    arc, radial = rng.uniform(-1.0, 1.0, size=2) * (spec.jitter_arc_m, spec.jitter_radial_m)
    offset = nominal - target_xy
    distance = float(np.linalg.norm(offset))
    if distance > 1e-6:
        # Along the circle about the target and radially: the distance moves by `radial` only.
        rotated = _rotation_z(arc / distance)[:2, :2] @ offset
        nominal = target_xy + rotated * (distance + radial) / distance
    return ObstaclePlacement(
        obstacle_type=obstacle_type,
        xy=nominal,
        yaw_rad=math.radians(placement.yaw_deg),
        on_pedestal=level_layout.on_pedestal,
        support_z=placement.support_z,
    )


def push_clear(
    lo: np.ndarray, hi: np.ndarray, centre: np.ndarray, radius: float, clearance: float
) -> np.ndarray:
    """The smallest xy offset, straight away from the box [lo, hi]'s centre, that moves the
    disc (centre, radius) at least ``clearance`` clear of the box; zero if it already is."""
    lo, hi, centre = (np.asarray(x, dtype=float) for x in (lo, hi, centre))

    def gap(c):
        return float(np.linalg.norm(c - np.clip(c, lo, hi))) - radius

    if gap(centre) >= clearance and not np.all((centre >= lo) & (centre <= hi)):
        return np.zeros(2)
    away = centre - (lo + hi) / 2
    away = away / np.linalg.norm(away) if np.linalg.norm(away) > 1e-9 else np.array([1.0, 0.0])
    low, high = 0.0, float(np.linalg.norm(hi - lo)) + radius + clearance  # high always clears
    for _ in range(30):  # bisection to well under a millimetre
        middle = (low + high) / 2
        if gap(centre + middle * away) >= clearance:
            high = middle
        else:
            low = middle
    return high * away


# --------------------------------------------------------------------------------------------
# Level III: a straight-line motion across the gripper's way to the target


@dataclass(frozen=True, eq=False)
class PlannedMotion:
    obstacle_type: str
    yaw_rad: float
    start_step: int
    duration_steps: int
    p_start: np.ndarray  # (3,) world, read-only
    p_end: np.ndarray  # (3,)
    clearance_m: float  # smallest gap to objects, fixtures and bounds along the sweep
    bearing_deg: float  # of the crossing point about the target, from the way (0: on it)

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_start", _frozen_array(self.p_start, (3,)))
        object.__setattr__(self, "p_end", _frozen_array(self.p_end, (3,)))


def _sweep_gaps(
    lo: np.ndarray,
    hi: np.ndarray,
    circles: np.ndarray,
    boxes: np.ndarray,
    bounds: tuple[float, float, float, float],
) -> np.ndarray:
    """Smallest signed gap per candidate between its swept boxes (lo, hi: (C, P, 2)) and the
    circles (M, 3: x, y, r), boxes (K, 4: xmin ymin xmax ymax) and the inside of ``bounds``.

    Negative gaps are overlaps (for a circle centre inside a box: minus the radius).
    """
    xmin, ymin, xmax, ymax = bounds
    gap = np.minimum.reduce(
        [lo[..., 0] - xmin, lo[..., 1] - ymin, xmax - hi[..., 0], ymax - hi[..., 1]]
    ).min(axis=1)
    if len(circles):
        centre, radius = circles[:, :2], circles[:, 2]
        nearest = np.clip(centre, lo[:, :, None, :], hi[:, :, None, :])  # (C, P, M, 2)
        distance = np.linalg.norm(centre - nearest, axis=-1) - radius
        inside = np.all(nearest == centre, axis=-1)
        distance = np.where(inside, -radius, distance)
        gap = np.minimum(gap, distance.min(axis=(1, 2)))
    if len(boxes):
        separation = np.maximum(
            boxes[:, :2] - hi[:, :, None, :], lo[:, :, None, :] - boxes[:, 2:]
        )  # (C, P, K, 2): positive along an axis where the boxes are apart
        apart = np.linalg.norm(np.maximum(separation, 0.0), axis=-1)
        distance = np.where(np.any(separation > 0, axis=-1), apart, separation.max(axis=-1))
        gap = np.minimum(gap, distance.min(axis=(1, 2)))
    return gap


_SWEEP_SAMPLES = 33  # boxes checked along each candidate's sweep (about 1 cm apart)
_APPROACH_SCALES = (1.0, 0.5, 0.25)
_MIN_TRAVEL_M = 0.05  # shorter motions are not tried: the obstacle must visibly move
_BATCHES = 4  # batches of `candidates` draws tried before settling for the best gap
# The open gripper starts with its fingertips about 0.254 m above the workspace surface (tabletop
# scenes, after the settling steps): an obstacle taller than this must not start under it.
_GRIPPER_START_HEIGHT_M = 0.25
_GRIPPER_START_RADIUS_M = 0.06  # the fingers' reach about the grip point, xy


def level_three_motion(
    spec: LayoutSpec,
    *,
    scene: SceneSpec,
    obstacle_type: str,
    yaw_rad: float,
    target_xy: Sequence[float],
    others: Sequence[tuple[np.ndarray, float]],
    keepouts: Sequence[tuple[float, float, float, float]],
    rng: np.random.Generator,
) -> PlannedMotion:
    """A seeded straight-line motion that cuts across the gripper's way to the target.

    The way is the line from the target towards the gripper's start (xy). Each seeded draw
    picks a crossing point ``crossing_from_target_m`` from the target at a bearing about it
    (0: on the way), a travel direction across that bearing (up to ``crossing_angle_deg`` off
    perpendicular, from a random side), a start ``approach_m`` before the crossing point, an end
    ``overshoot_m`` past it, a start step and a quarter-turn of the obstacle's yaw (so the moka
    pot's handle fits crowded scenes). A draw is clear when the obstacle's collision boxes keep
    ``clearance_m`` along the whole sweep from the other objects (``others``: (xy, radius),
    the target included), the fixtures (``keepouts``) and inside the scene's bounds.

    Taken is the first clear draw, preferring crossings on the way (bearing within 45 degrees),
    then beside the target (within 90), then anywhere about it, and full approaches over
    halved or quartered ones (crowded scenes). Up to _BATCHES batches of ``candidates`` draws
    are tried; if none is clear, the draw with the largest gap is returned (see
    ``PlannedMotion.clearance_m``).
    """
    rule = spec.motion
    shape = collision_shape(obstacle_model(obstacle_type))
    yaws = yaw_rad + np.arange(4) * (np.pi / 2)
    footprints = []
    for yaw in yaws:
        corners = shape.posed(obstacle_rotation(obstacle_type, float(yaw)))
        footprints.append((corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)))
    lower, upper = (np.array([f[i] for f in footprints]) for i in (0, 1))
    z = scene.surface_z + shape.bottom_below_origin(obstacle_rotation(obstacle_type, 0.0))
    z += rule.lift_m  # driven just clear of the surface it stands on
    tall = shape.height(obstacle_rotation(obstacle_type, 0.0)) + rule.lift_m
    gripper = np.array([[*scene.gripper_start_xy, _GRIPPER_START_RADIUS_M]])
    unbounded = (-np.inf, -np.inf, np.inf, np.inf)
    target = np.asarray(target_xy, dtype=float)
    towards_gripper = np.asarray(scene.gripper_start_xy, dtype=float) - target
    length = float(np.linalg.norm(towards_gripper))
    # A target right under the gripper's start: the arm comes straight down; any side will do.
    way = towards_gripper / length if length > 1e-3 else np.array([1.0, 0.0])
    circles = np.array([(*np.asarray(xy, dtype=float), r) for xy, r in others]).reshape(-1, 3)
    boxes = np.asarray(keepouts, dtype=float).reshape(-1, 4)
    along = np.linspace(0.0, 1.0, _SWEEP_SAMPLES)[None, :, None]

    best = None  # (gap, draws, index, start xy, end xy)
    for _ in range(_BATCHES):
        draws = _draw_crossings(rule, rng, way, target)
        ends = draws["crossing"] + draws["overshoot"][:, None] * draws["travel"]
        tiers = np.searchsorted(np.radians([45.0, 90.0]), np.abs(draws["bearing"]))
        for tier in range(3):
            for scale in _APPROACH_SCALES:
                approach = scale * draws["approach"]
                chosen = np.nonzero(
                    (tiers == tier) & (approach + draws["overshoot"] >= _MIN_TRAVEL_M)
                )[0]
                if not len(chosen):
                    continue
                starts = (
                    draws["crossing"][chosen]
                    - (approach[chosen])[:, None] * draws["travel"][chosen]
                )
                turn = draws["turn"][chosen]

                def gaps_along(fractions, starts=starts, stops=ends[chosen], turn=turn):
                    sweep = starts[:, None, :] + fractions * (stops - starts)[:, None, :]
                    return _sweep_gaps(
                        sweep + lower[turn][:, None, :],
                        sweep + upper[turn][:, None, :],
                        circles,
                        boxes,
                        scene.bounds,
                    )

                # Cheap first: the two end points; the whole sweep only where both are clear.
                gaps = gaps_along(along[:, [0, -1]])
                promising = np.nonzero(gaps >= rule.clearance_m)[0]
                if len(promising):
                    full = gaps_along(
                        along, starts[promising], ends[chosen][promising], turn[promising]
                    )
                    gaps[promising] = full
                if tall > _GRIPPER_START_HEIGHT_M:  # it rests at its start while the arm waits
                    at_start = starts[:, None, :]
                    gaps = np.minimum(
                        gaps,
                        _sweep_gaps(
                            at_start + lower[turn][:, None, :],
                            at_start + upper[turn][:, None, :],
                            gripper,
                            np.zeros((0, 4)),
                            unbounded,
                        ),
                    )
                clear = gaps >= rule.clearance_m
                pick = int(np.argmax(clear)) if clear.any() else int(np.argmax(gaps))
                if best is None or clear[pick] or gaps[pick] > best[0]:
                    best = (
                        float(gaps[pick]),
                        draws,
                        int(chosen[pick]),
                        starts[pick],
                        ends[chosen][pick],
                    )
                if clear[pick]:
                    return _planned(obstacle_type, yaws, rule, z, *best)
    # Nothing clear: the best draw's gap may have come from its end points alone; measure it.
    assert best is not None
    gap, draws, index, start, end = best
    sweep = start[None, None, :] + along * (end - start)[None, None, :]
    turn = draws["turn"][index]
    exact = _sweep_gaps(sweep + lower[turn], sweep + upper[turn], circles, boxes, scene.bounds)
    return _planned(obstacle_type, yaws, rule, z, float(exact[0]), draws, index, start, end)


def _planned(obstacle_type, yaws, rule, z, gap, draws, index, start, end) -> PlannedMotion:
    return PlannedMotion(
        obstacle_type=obstacle_type,
        yaw_rad=float(yaws[draws["turn"][index]]),
        start_step=int(draws["start_step"][index]),
        duration_steps=rule.duration_steps,
        p_start=(*start, z),
        p_end=(*end, z),
        clearance_m=gap,
        bearing_deg=float(np.degrees(draws["bearing"][index])),
    )


def _draw_crossings(rule: MotionRule, rng: np.random.Generator, way, target) -> dict:
    """One batch of ``rule.candidates`` seeded crossing draws (see level_three_motion)."""
    count = rule.candidates
    distance = rng.uniform(*rule.crossing_from_target_m, size=count)
    bearing = np.radians(rng.uniform(-180.0, 180.0, size=count))
    angle = np.radians(rng.uniform(*rule.crossing_angle_deg, size=count))
    side = np.where(rng.uniform(size=count) < 0.5, 1.0, -1.0)
    approach = rng.uniform(*rule.approach_m, size=count)
    overshoot = rng.uniform(*rule.overshoot_m, size=count)
    start_step = rng.integers(rule.start_step[0], rule.start_step[1] + 1, size=count)
    turn = rng.integers(0, 4, size=count)
    # The crossing point lies `distance` from the target at `bearing` from the way (0: on the
    # way, between target and gripper); the obstacle travels across that radial direction,
    # turned by `angle`.
    cos_b, sin_b = np.cos(bearing), np.sin(bearing)
    radial = np.stack([cos_b * way[0] - sin_b * way[1], sin_b * way[0] + cos_b * way[1]], axis=1)
    perpendicular = np.stack([-radial[:, 1], radial[:, 0]], axis=1)
    travel = -side[:, None] * (
        np.cos(angle)[:, None] * perpendicular + np.sin(angle)[:, None] * radial
    )
    return {
        "bearing": bearing,
        "approach": approach,
        "overshoot": overshoot,
        "start_step": start_step,
        "turn": turn,
        "crossing": target + distance[:, None] * radial,
        "travel": travel,
    }
