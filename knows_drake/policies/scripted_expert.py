"""A privileged scripted expert for LIBERO pick-and-place tasks (framework-free).

The expert reads privileged ground truth (end-effector pose X_WE, finger positions, the poses
X_WO of every movable BDDL object) and emits LIBERO's 7-D normalised delta action at 20 Hz:
three position deltas (+-0.05 m per unit), three world-frame axis-angle deltas (+-0.5 rad per
unit) and the gripper command (-1 open, +1 close).

A task is a `PickPlacePlan`: one `PickPlaceStep` per object to move (two for the libero_10
two-object tasks), derived from the BDDL goal by `derive_plan`. Each step runs a small phase
machine

    APPROACH -> DESCEND -> CLOSE -> LIFT -> CARRY -> LOWER -> RELEASE -> RETREAT
    (-> HOME -> APPROACH for the next object, or DONE)

with saturated proportional position control (plus a small integral term near the target: the
OSC controller otherwise settles 5-10 mm short) and the gripper kept pointing straight down,
its fingers turned (yaw only) to the object's grasp axis. During CARRY and LOWER the expert
steers the *object* (its live pose) onto the destination, so a grasp that sits a few
millimetres off does not shift the placement; LOWER releases once the object is just above its
resting surface or stops moving (it touched down, or the hand rests on a basket rim). A grasp
that does not lift the object (or an object that drops while carried) sends the step back to
APPROACH with a freshly planned grasp, up to `ExpertConfig.max_grasp_attempts` tries; then the
expert gives up and holds still (DONE). Between two objects it returns to where the episode
started (HOME): going straight on folded the arm into its joint limits.

The expert is a pure function of (state, observation): `ScriptedExpert.step(state, ...)`
returns the action and the next state, where the state is a small float vector, so that a Drake
LeafSystem can keep it as discrete state (`knows_drake.systems.scripted_expert`). `act()` is a
stateful convenience wrapper for plain Python loops.

States the expert did not reach itself (another policy drove the arm, a safety filter pushed
it, the object was dropped): `ScriptedExpert.reenter` derives a state from the observation
alone (is an object held, is it lifted, is it placed, is the hand in the descent corridor
above the grasp or low beside something; the rule is in its docstring), and
`ScriptedExpert.inconsistency` says when a remembered state no longer fits what is observed.
`ExpertLabeller` combines them to label every state of someone else's episode with the action
the expert would take from there (DAgger, `knows_drake.evaluation.dagger`): it keeps stepping
its own state and re-enters only where that state stops fitting, so along the expert's own
path its labels are the expert's actions exactly.

Grasp geometry (measured in MuJoCo on the LIBERO assets, see `OBJECT_MODELS`): the black bowl
and the mugs are grasped on the rim wall, one finger inside and one outside (closing at the
bowl's centre lifts nothing: it is hollow); boxes, cans and bottles at the top, fingers across
the short horizontal side. Fingers close along the end-effector x axis; the finger pads span
1.2 cm above to 0.4 cm below the grip site, the fingertips reach 1.2 cm below it and the hand
starts 2.6 cm above it; the inner pad faces are 7.8 cm apart when open.
"""

from __future__ import annotations

import enum
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from knows_drake.benchmark.bddl import BddlSymbols, bddl_symbols
from knows_drake.cbf.actions import ACTION_SIZE, GRIPPER_INDEX, OscActionScaling

GRIPPER_OPEN = -1.0
GRIPPER_CLOSE = 1.0

# --------------------------------------------------------------------------- BDDL and plans


class UnsupportedTaskError(NotImplementedError):
    """The scripted expert cannot do this task (drawers, knobs, containers that need opening)."""


DestinationKind = Literal["object", "object_region", "fixture_region"]


@dataclass(frozen=True)
class Destination:
    """Where a step puts its object.

    kind "object": on/in a movable object (plate_1, akita_black_bowl_1), tracked live;
    "object_region": a region of a movable object (basket_1_contain_region), tracked live
    through its `anchor`; "fixture_region": a region of a fixture or of the table
    (flat_stove_1_cook_region, wooden_cabinet_1_top_side, ..._plate_right_region), which does
    not move: its world position comes from `fixed_targets_from_scene` (or the caller).
    """

    name: str  # BDDL name as it appears in the goal
    kind: DestinationKind
    anchor: str  # the movable object or fixture the destination belongs to
    anchor_type: str


@dataclass(frozen=True)
class PickPlaceStep:
    object_name: str
    object_type: str
    relation: Literal["On", "In"]
    destination: Destination


@dataclass(frozen=True)
class PickPlacePlan:
    task: str
    steps: tuple[PickPlaceStep, ...]


def derive_plan(bddl: str | os.PathLike, *, task: str | None = None) -> PickPlacePlan:
    """The pick-and-place plan of a LIBERO task from its BDDL goal predicates.

    `bddl` is a BDDL file path or the BDDL text itself. Every goal atom must be `(On A B)` or
    `(In A B)` with A a movable object of a known kind and B a movable object, a region of one,
    or a region of a fixture/table the expert can reach from above. Anything else (opening or
    closing drawers and microwaves, turning knobs, putting things inside fixtures) raises
    `UnsupportedTaskError` naming the task and the atom. Steps keep the goal's order.
    """
    if isinstance(bddl, os.PathLike) or (isinstance(bddl, str) and "(" not in bddl):
        path = Path(bddl)
        text = path.read_text()
        task = task or path.stem
    else:
        text = str(bddl)
    task = task or "<bddl text>"
    symbols = bddl_symbols(text)
    steps = []
    for atom in symbols.goal:
        where = f"task {task!r}: goal atom ({atom.name} {' '.join(atom.args)})"
        relation = atom.name.capitalize()
        if relation not in ("On", "In") or len(atom.args) != 2:
            raise UnsupportedTaskError(
                f"{where}: the scripted expert only does pick-and-place (On/In), "
                f"not {atom.name!r} (drawers, doors, knobs)"
            )
        moved, target = atom.args
        if moved not in symbols.objects:
            raise UnsupportedTaskError(f"{where}: {moved!r} is not a movable object")
        moved_type = symbols.objects[moved]
        if moved_type not in OBJECT_MODELS or OBJECT_MODELS[moved_type].grasp is None:
            raise UnsupportedTaskError(
                f"{where}: no grasp known for objects of type {moved_type!r}"
            )
        destination = _destination(target, symbols, where)
        if destination.kind == "fixture_region" and relation == "In":
            raise UnsupportedTaskError(
                f"{where}: putting objects inside a fixture ({destination.anchor}) needs a "
                "drawer, door or shelf manoeuvre the expert does not have"
            )
        if destination.kind != "fixture_region":
            model = OBJECT_MODELS.get(destination.anchor_type)
            if model is None or model.support_height is None:
                raise UnsupportedTaskError(
                    f"{where}: no placement geometry known for {destination.anchor_type!r}"
                )
        steps.append(PickPlaceStep(moved, moved_type, relation, destination))
    if not steps:
        raise UnsupportedTaskError(f"task {task!r}: the goal has no atoms")
    return PickPlacePlan(task=task, steps=tuple(steps))


def _destination(name: str, symbols: BddlSymbols, where: str) -> Destination:
    if name in symbols.objects:
        return Destination(name, "object", name, symbols.objects[name])
    anchor = symbols.regions.get(name)
    if anchor is None:
        raise UnsupportedTaskError(f"{where}: unknown destination {name!r}")
    if anchor in symbols.objects:
        return Destination(name, "object_region", anchor, symbols.objects[anchor])
    if anchor in symbols.fixtures:
        return Destination(name, "fixture_region", anchor, symbols.fixtures[anchor])
    raise UnsupportedTaskError(f"{where}: region {name!r} belongs to unknown {anchor!r}")


# --------------------------------------------------------------------------- object geometry

GraspStyle = Literal["top", "rim"]


@dataclass(frozen=True)
class GraspSpec:
    """Where the grip site goes on an object and how the fingers are turned.

    "top": at the centre of the object's footprint, `depth` below its top, fingers across the
    shorter horizontal side of the bounding box. "rim": on the wall at `radius` from the body
    centre `centre_O`, `depth` below the top, fingers radial (one inside, one outside the wall);
    `directions_O` lists the allowed radial directions in the object frame (perpendicular to a
    mug's handle), empty for a rotationally symmetric object (the bowl).
    """

    style: GraspStyle
    depth: float
    centre_O: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    directions_O: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class ObjectModel:
    """Bounding box of an object in its own frame O (collision geoms, measured) and how to use it.

    `support_height`: height above the box bottom on which objects placed on/in this one come
    to rest (None: not a destination).
    """

    lo_O: tuple[float, float, float]
    hi_O: tuple[float, float, float]
    grasp: GraspSpec | None = None
    support_height: float | None = None


_Y = (0.0, 1.0, 0.0)
_MINUS_Y = (0.0, -1.0, 0.0)

OBJECT_MODELS: dict[str, ObjectModel] = {
    # Hollow bowl, wall top 5.2 cm above the origin.
    "akita_black_bowl": ObjectModel(
        (-0.054, -0.054, 0.002),
        (0.053, 0.053, 0.052),
        GraspSpec("rim", depth=0.022, radius=0.045),
        support_height=0.006,
    ),
    "plate": ObjectModel((-0.068, -0.068, -0.003), (0.070, 0.069, 0.016), support_height=0.006),
    "basket": ObjectModel((-0.084, -0.079, 0.004), (0.085, 0.079, 0.146), support_height=0.01),
    # Mugs: body centre offset from the origin, handle along the object's x axis.
    "porcelain_mug": ObjectModel(
        (-0.065, -0.049, 0.002),
        (0.060, 0.047, 0.108),
        GraspSpec(
            "rim",
            depth=0.025,
            centre_O=(0.012, 0.0, 0.0),
            radius=0.044,
            directions_O=(_Y, _MINUS_Y),
        ),
    ),
    "white_yellow_mug": ObjectModel(
        (-0.071, -0.053, 0.0),
        (0.068, 0.053, 0.103),
        GraspSpec(
            "rim",
            depth=0.025,
            centre_O=(-0.018, 0.0, 0.0),
            radius=0.049,
            directions_O=(_Y, _MINUS_Y),
        ),
    ),
    # Boxes, cans and bottles: grasped at the top.
    "alphabet_soup": ObjectModel(
        (-0.031, -0.039, -0.035), (0.031, 0.038, 0.028), GraspSpec("top", depth=0.025)
    ),
    "tomato_sauce": ObjectModel(
        (-0.031, -0.039, -0.034), (0.031, 0.038, 0.028), GraspSpec("top", depth=0.025)
    ),
    "cream_cheese": ObjectModel(
        (-0.041, -0.021, -0.009), (0.041, 0.021, 0.009), GraspSpec("top", depth=0.006)
    ),
    "butter": ObjectModel(
        (-0.038, -0.020, -0.009), (0.038, 0.020, 0.009), GraspSpec("top", depth=0.006)
    ),
    "chocolate_pudding": ObjectModel(
        (-0.041, -0.023, -0.013), (0.040, 0.023, 0.014), GraspSpec("top", depth=0.012)
    ),
    "bbq_sauce": ObjectModel(
        (-0.023, -0.015, -0.055), (0.023, 0.015, 0.052), GraspSpec("top", depth=0.03)
    ),
    "ketchup": ObjectModel(
        (-0.028, -0.072, -0.018), (0.029, 0.073, 0.019), GraspSpec("top", depth=0.03)
    ),
    "salad_dressing": ObjectModel(
        (-0.027, -0.073, -0.018), (0.025, 0.073, 0.018), GraspSpec("top", depth=0.03)
    ),
    "milk": ObjectModel(
        (-0.026, -0.070, -0.026), (0.027, 0.061, 0.026), GraspSpec("top", depth=0.035)
    ),
    "orange_juice": ObjectModel(
        (-0.027, -0.070, -0.026), (0.026, 0.061, 0.026), GraspSpec("top", depth=0.035)
    ),
    # Neighbours only (never picked here): their boxes keep the hand clear of them.
    "cookies": ObjectModel((-0.031, -0.041, -0.009), (0.031, 0.041, 0.009)),
    "glazed_rim_porcelain_ramekin": ObjectModel((-0.045, -0.044, 0.001), (0.045, 0.045, 0.043)),
    "red_coffee_mug": ObjectModel((-0.061, -0.047, -0.002), (0.062, 0.046, 0.131)),
    "wine_bottle": ObjectModel(
        (-0.021, -0.022, 0.001), (0.022, 0.022, 0.158), GraspSpec("top", depth=0.04)
    ),
}


# --------------------------------------------------------------------------- fixed destinations


@dataclass(frozen=True)
class FixedTarget:
    """A destination that does not move: where the object's footprint centre goes (p_W, x y),
    the height it rests at (`support_z`, world) and the height it must clear (`clear_z`)."""

    p_W: tuple[float, float, float]
    support_z: float
    clear_z: float


def fixed_targets_from_scene(plan: PickPlacePlan, scene) -> dict[str, FixedTarget]:
    """World targets for the plan's fixture-region destinations, read from a LiberoScene.

    The region is LIBERO's site of that name; the resting height is the top of the fixture's
    collision geometry under the region's footprint (the stove's burner plate, the cabinet
    top, the table), measured from the live MuJoCo model.
    """
    import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

    env = scene.env.env
    model, data = scene.model, scene.data
    mujoco.mj_forward(model, data)
    targets: dict[str, FixedTarget] = {}
    for step in plan.steps:
        destination = step.destination
        if destination.kind != "fixture_region" or destination.name in targets:
            continue
        site = env.object_sites_dict[destination.name]
        p_WS = np.array(data.site(destination.name).xpos)
        half_xy = np.abs(np.array(site.size[:2], dtype=float))
        # The table is part of the arena (no body of its own in LIBERO's index): its regions
        # are sites whose top face is the table surface.
        root = env.obj_body_id.get(destination.anchor)
        top_z = -np.inf
        for geom in _collision_geoms_under(model, root) if root is not None else ():
            lo, hi = _geom_world_aabb(model, data, geom)
            overlaps = np.all(lo[:2] < p_WS[:2] + half_xy) and np.all(hi[:2] > p_WS[:2] - half_xy)
            if overlaps and hi[2] < p_WS[2] + 0.3:
                top_z = max(top_z, hi[2])
        if not np.isfinite(top_z):
            top_z = float(p_WS[2] + site.size[2])
        targets[destination.name] = FixedTarget(
            p_W=tuple(float(x) for x in p_WS), support_z=float(top_z), clear_z=float(top_z)
        )
    return targets


def fixture_boxes_from_scene(scene) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World boxes (lo_W, hi_W) of the collision geometry of each BDDL fixture of a
    LiberoScene (the table, part of the arena, is not among them)."""
    import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

    env = scene.env.env
    model, data = scene.model, scene.data
    mujoco.mj_forward(model, data)
    boxes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in scene.fixture_names:
        root = env.obj_body_id.get(name)
        if root is None:
            continue
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for geom in _collision_geoms_under(model, root):
            geom_lo, geom_hi = _geom_world_aabb(model, data, geom)
            lo, hi = np.minimum(lo, geom_lo), np.maximum(hi, geom_hi)
        if np.all(np.isfinite(lo)):
            boxes[name] = (lo, hi)
    return boxes


def _collision_geoms_under(model, root: int) -> list[int]:
    """Collision geoms of the bodies in the subtree of body `root`."""
    geoms = []
    for geom in range(model.ngeom):
        if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue
        body = int(model.geom_bodyid[geom])
        while body not in (0, root):
            body = int(model.body_parentid[body])
        if body == root:
            geoms.append(geom)
    return geoms


def _geom_world_aabb(model, data, geom: int) -> tuple[np.ndarray, np.ndarray]:
    centre, half = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
    R = data.geom_xmat[geom].reshape(3, 3)
    p = data.geom_xpos[geom] + R @ centre
    extent = np.abs(R) @ half
    return p - extent, p + extent


# --------------------------------------------------------------------------- the phase machine


class Phase(enum.IntEnum):
    APPROACH = 0  # above the grasp point, gripper open, fingers turned
    DESCEND = 1  # down to the grasp point
    CLOSE = 2  # close until the fingers stop
    LIFT = 3  # up to the carry height; checks the object came along
    CARRY = 4  # object over the destination
    LOWER = 5  # object down onto the destination
    RELEASE = 6  # open and let the object settle
    RETREAT = 7  # up, then the next step (or DONE)
    DONE = 8  # hold still, gripper open
    HOME = 9  # between two steps: back to where the episode started


# Layout of the state vector (all floats so that Drake can hold it as discrete state).
_STEP = 0  # index of the plan step being worked on
_PHASE = 1
_TICKS = 2  # ticks spent in the phase
_ATTEMPTS = 3  # failed grasps (or drops) in this step
_Z_CLOSE = 4  # object height when the fingers closed (did it rise with the hand?)
_P_PREV = slice(5, 8)  # EE position at the previous tick (stall detection)
_STALL = 8  # consecutive ticks without motion
_OPENING_PREV = 9  # finger opening at the previous tick
_P_OG = slice(10, 13)  # grasp point in the object frame, planned once per attempt
_YAW = 13  # finger-axis yaw (world) for this attempt, locked: a held object turning in the
# hand must not turn the target with it (that feedback spun the wrist into its limit)
_Z_TARGET = 14  # phase-specific height target (carry bottom height, retreat height)
_PLACED = 15  # 1 while retreating from a placement, 0 while retreating from a failed grasp
_HAVE_PREV = 16  # 1 once _P_PREV and _OPENING_PREV hold a previous tick
_HAVE_GRASP = 17  # 1 while _P_OG and _YAW hold the grasp planned for this attempt
_INTEGRAL = slice(18, 21)  # integrated position error (m * ticks) of the current phase
_HOME = slice(21, 24)  # end-effector position at the first tick
_HOME_YAW = 24
_HAVE_HOME = 25
STATE_SIZE = 26


@dataclass(frozen=True)
class ExpertConfig:
    """Gains, speeds, heights and timeouts (metres, ticks of 0.05 s)."""

    position_gain: float = 1.0  # action = gain * error / 0.05 m, then saturated
    # Integral term: the OSC controller settles 5-10 mm short under gravity and load (measured),
    # enough to miss LIBERO's 3 cm "On" tolerance after a carry; reset at every phase change.
    integral_gain: float = 0.15
    integral_limit: float = 0.03  # |integral_gain * integral| at most this many metres
    integral_zone: float = 0.02  # integrate an axis only while its error is below this
    rotation_gain: float = 1.0
    fast_speed: float = 1.0  # saturation (normalised action) while travelling
    slow_speed: float = 0.5  # near objects (descend, lower)
    hover_height: float = 0.08  # approach point above the grasp point
    lift_height: float = 0.10  # carry: object bottom this much above min(start, destination)
    lift_off: float = 0.04  # carry: object bottom at least this much above where it started
    carry_clearance: float = 0.05  # object bottom above the destination's top while carrying
    release_clearance: float = 0.01  # object bottom above the resting surface at release
    retreat_height: float = 0.08
    fingertip_clearance: float = 0.004  # fingertips above the surface the object stands on
    fingertip_below_site: float = 0.012  # measured: fingertips 1.2 cm below the grip site
    position_tolerance: float = 0.01
    fine_tolerance: float = 0.005
    yaw_tolerance: float = math.radians(6.0)
    place_xy_tolerance: float = 0.006
    close_ticks: int = 12
    release_ticks: int = 8
    min_lift: float = 0.02  # the object must rise this much with the hand, else the grasp failed
    min_opening: float = 0.002  # fingers closer than this hold nothing (a bowl wall: 6-9 mm)
    drop_distance: float = 0.06  # grasp point further than this from the hand: dropped
    stall_speed: float = 0.0015  # m per tick
    stall_ticks: int = 3
    # DESCEND: a stall within this height of the grasp point means "touched down" (LOWER
    # releases on any stall).
    blocked_zone: float = 0.03
    max_grasp_attempts: int = 3
    rim_side_W: tuple[float, float, float] = (-1.0, 0.0, 0.0)  # rim grasps: towards the robot
    # The hand's collision box (measured): 20 cm along the finger axis, 6.4 cm across.
    hand_half_length: float = 0.10
    hand_half_width: float = 0.032
    hand_margin: float = 0.015  # keep the hand this far from things when choosing a rim side
    finger_half_span: float = 0.047  # the fingers, up to 4.7 cm either side of the grasp point
    finger_half_width: float = 0.011
    finger_margin: float = 0.01
    hand_above_site: float = 0.026  # the hand's underside above the grip site
    phase_timeout: int = 60
    retreat_timeout: int = 20
    home_timeout: int = 40
    # Re-entry (ScriptedExpert.reenter, .inconsistency): what an observation says about the task.
    held_max_opening: float = 0.072  # wider than this the fingers hold nothing (open: 7.9 cm)
    hold_margin: float = 0.015  # held: the grip site within the object's box grown by this
    opening_speed: float = 0.001  # fingers parting faster than this (m per tick) hold nothing
    placed_xy_tolerance: float = 0.03  # placed: object origin this near the destination's x y
    placed_z_tolerance: float = 0.03  # and its bottom at most this above the resting surface
    reentry_lower_radius: float = 0.02  # a held object this near the destination: LOWER
    descend_radius: float = 0.015  # hand this near the grasp's x y (and between it and hover)
    descend_keep_radius: float = 0.03  # a DESCEND or CLOSE the hand has left by more: re-enter
    descend_yaw_tolerance: float = math.radians(15.0)
    low_margin: float = 0.02  # "low": the hand this far below the hover point
    beside_distance: float = 0.05  # "beside": the hand's x y this near an object's box
    home_radius: float = 0.15  # hand this near the previous destination: back HOME first
    replan_distance: float = 0.02  # APPROACH: the grasp a fresh plan gives moved by more
    replan_yaw: float = math.radians(20.0)
    scaling: OscActionScaling = field(default_factory=OscActionScaling)


def _pose_parts(X) -> tuple[np.ndarray, np.ndarray]:
    """(p, R) from a Pose-like object (.translation/.rotation arrays) or a 4x4 matrix."""
    if isinstance(X, np.ndarray):
        return X[:3, 3], X[:3, :3]
    return np.asarray(X.translation, dtype=float), np.asarray(X.rotation, dtype=float)


def _box_corners_O(model: ObjectModel) -> np.ndarray:
    lo, hi = np.array(model.lo_O), np.array(model.hi_O)
    return np.array(
        [
            [(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ]
    )


def _world_box(model: ObjectModel, p_WO, R_WO) -> tuple[np.ndarray, np.ndarray]:
    corners_W = _box_corners_O(model) @ R_WO.T + p_WO
    return corners_W.min(axis=0), corners_W.max(axis=0)


def _type_of(name: str) -> str:
    """BDDL instance name -> type: akita_black_bowl_1 -> akita_black_bowl."""
    return re.sub(r"_\d+$", "", name)


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_RIM_SIDE_ANGLES = tuple(math.radians(a) for a in (0, 30, -30, 60, -60, 90, -90))


def _rectangle_overlaps_box(centre, u, half_length, half_width, lo, hi) -> bool:
    """Whether a rectangle (centre, unit long axis u, half sizes) overlaps the x-y extent of
    an axis-aligned box (lo, hi): separating-axis test on x, y, u and its normal."""
    u = np.asarray(u, dtype=float) / max(np.linalg.norm(u), 1e-12)
    v = np.array([-u[1], u[0]])
    box_centre, box_half = (lo[:2] + hi[:2]) / 2.0, (hi[:2] - lo[:2]) / 2.0
    d = np.asarray(centre, dtype=float) - box_centre
    for axis in range(2):
        if abs(d[axis]) > box_half[axis] + half_length * abs(u[axis]) + half_width * abs(v[axis]):
            return False
    for axis, half in ((u, half_length), (v, half_width)):
        if abs(d @ axis) > half + box_half @ np.abs(axis):
            return False
    return True


def _xy_distance_to_box(p, lo, hi) -> float:
    """Horizontal distance from point p to the x-y extent of the box (lo, hi); 0 inside."""
    gap = np.maximum(np.maximum(lo[:2] - p[:2], p[:2] - hi[:2]), 0.0)
    return float(np.linalg.norm(gap))


def _opening(gripper_qpos) -> float:
    gripper_qpos = np.asarray(gripper_qpos, dtype=float)
    return float(gripper_qpos[0] - gripper_qpos[1])


def _opening_rate(state, opening: float) -> float:
    """How fast the fingers part (m per tick) since the tick `state` remembers (0: none)."""
    return float(opening - state[_OPENING_PREV]) if state[_HAVE_PREV] > 0 else 0.0


def _yaw_of(axis_W) -> float:
    return math.atan2(axis_W[1], axis_W[0])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _rotation_down(yaw: float) -> np.ndarray:
    """R_WE with the gripper pointing straight down and the finger axis (x_E) at `yaw`."""
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (log map)."""
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos_angle)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * axis
    if math.pi - angle < 1e-4:
        # Near pi the skew part vanishes: take the axis from the symmetric part.
        eigenvalues, eigenvectors = np.linalg.eigh((R + R.T) / 2.0)
        return angle * eigenvectors[:, np.argmax(eigenvalues)]
    return angle * axis / (2.0 * math.sin(angle))


class ScriptedExpert:
    """Privileged pick-and-place expert: plan + observation -> 7-D normalised delta action.

    `fixed_targets` gives the world targets of fixture-region destinations (see
    `fixed_targets_from_scene`); object and object-region destinations are tracked live.
    `fixture_boxes` (name -> world box (lo_W, hi_W), see `fixture_boxes_from_scene`) lets rim
    grasps keep the hand clear of fixtures (cabinets, racks) as well as of movable objects.
    """

    def __init__(
        self,
        plan: PickPlacePlan,
        *,
        fixed_targets: Mapping[str, FixedTarget] | None = None,
        fixture_boxes: Mapping[str, tuple] | None = None,
        config: ExpertConfig | None = None,
    ):
        self.plan = plan
        self.config = config or ExpertConfig()
        self.fixed_targets = dict(fixed_targets or {})
        self.fixture_boxes = {
            name: (np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
            for name, (lo, hi) in (fixture_boxes or {}).items()
        }
        for step in plan.steps:
            if step.object_type not in OBJECT_MODELS:
                raise UnsupportedTaskError(
                    f"task {plan.task!r}: no object model for {step.object_type!r}"
                )
            destination = step.destination
            if destination.kind == "fixture_region":
                if destination.name not in self.fixed_targets:
                    raise ValueError(
                        f"fixed_targets must give the world target of {destination.name!r} "
                        "(see fixed_targets_from_scene)"
                    )
            elif OBJECT_MODELS.get(destination.anchor_type) is None:
                raise UnsupportedTaskError(
                    f"task {plan.task!r}: no object model for {destination.anchor_type!r}"
                )
        self._state = self.initial_state()

    @classmethod
    def from_scene(
        cls, plan: PickPlacePlan, scene, *, config: ExpertConfig | None = None
    ) -> ScriptedExpert:
        """An expert for `plan` with the static geometry (fixture-region targets, fixture
        boxes) read from a LiberoScene after its reset."""
        return cls(
            plan,
            fixed_targets=fixed_targets_from_scene(plan, scene),
            fixture_boxes=fixture_boxes_from_scene(scene),
            config=config,
        )

    # ------------------------------------------------------------------ state helpers

    def initial_state(self) -> np.ndarray:
        state = np.zeros(STATE_SIZE)  # APPROACH, plan step 0, nothing remembered yet
        state[_PHASE] = Phase.APPROACH
        return state

    @staticmethod
    def phase(state) -> Phase:
        return Phase(int(state[_PHASE]))

    @staticmethod
    def step_index(state) -> int:
        return int(state[_STEP])

    @staticmethod
    def ticks_in_phase(state) -> int:
        return int(state[_TICKS])

    @staticmethod
    def attempts(state) -> int:
        """Failed grasps (or drops) so far in the current step."""
        return int(state[_ATTEMPTS])

    @staticmethod
    def planned_grasp(state) -> tuple[np.ndarray, float] | None:
        """(grasp point p_OG in the object frame, finger yaw in W) of the current attempt, or
        None before it is planned (or between two objects)."""
        if state[_HAVE_GRASP] == 0:
            return None
        return np.array(state[_P_OG]), float(state[_YAW])

    def is_done(self, state) -> bool:
        return self.phase(state) == Phase.DONE

    # ------------------------------------------------------------------ stateful wrapper

    def reset(self) -> None:
        self._state = self.initial_state()

    @property
    def state(self) -> np.ndarray:
        return self._state.copy()

    def act(self, X_WE, gripper_qpos, object_poses: Mapping) -> np.ndarray:
        """One 20 Hz tick with the internally kept state (call reset() per episode)."""
        action, self._state = self.step(self._state, X_WE, gripper_qpos, object_poses)
        return action

    # ------------------------------------------------------------------ re-entry

    def reenter(
        self,
        X_WE,
        gripper_qpos,
        object_poses: Mapping,
        *,
        state=None,
        rest_z: Mapping[str, float] | None = None,
    ) -> np.ndarray:
        """A state from which `step` carries on from what is observed now, whatever led there.

        For states the expert did not reach itself (a learned policy drove the arm, a filter
        pushed it, something was dropped). The fingers hold a plan object when they are partly
        closed (opening between `min_opening` and `held_max_opening`), not parting faster than
        `opening_speed`, and the grip site is within its box grown by `hold_margin` (of several,
        the nearest box). The plan step is that object's, else the first whose object does not
        rest on its destination; then, in this order:

        - the fingers hold an object that rests on its destination: RELEASE;
        - the fingers hold the step's object: not lifted (its origin less than `min_lift` above
          `rest_z`, or no `rest_z` for it): CLOSE, which tightens the grip before LIFT; lifted:
          LOWER if it is within `reentry_lower_radius` of the destination's x y and not above
          the carry height, else LIFT below the carry height, else CARRY. The grasp kept is the
          one observed (grip site in the object frame, the fingers' current yaw), the carry
          height is LIFT's for an object that rested at `rest_z`;
        - the hand is low beside the object of the step before (below its top plus
          `retreat_height`, within `beside_distance` of its box): RETREAT from that placement
          (then HOME, or DONE after the last step);
        - every object is placed: DONE;
        - otherwise a grasp is planned afresh: fingers open (or parting) and the hand in the
          descent corridor (within `descend_radius` of the grasp's x y, from `low_margin` below
          the grasp to `low_margin` above the hover point, fingers within
          `descend_yaw_tolerance`): DESCEND;
        - the hand more than `low_margin` below the hover point and within `beside_distance` of
          any object's box: RETREAT (straight up to the hover height, the gripper opening), then
          APPROACH with a fresh grasp; a straight line to the hover point would sweep through it;
        - a later step with the hand within `home_radius` of the step before's destination:
          HOME (as the expert does between two objects);
        - else APPROACH.

        `state` lends what an observation cannot tell: where the episode started (HOME) and
        the previous tick's hand position and opening (stall detection, and whether the
        fingers are parting: without it they are taken as still); grasp attempts start
        again from zero. `rest_z` gives each object's origin height where it last rested (the
        ExpertLabeller tracks it); without it a held object is taken as not yet lifted.
        """
        cfg = self.config
        p_WE, R_WE = _pose_parts(X_WE)
        opening = _opening(gripper_qpos)
        rest_z = rest_z or {}
        steps = self.plan.steps
        new = self.initial_state()
        rate = 0.0
        if state is not None:
            state = np.asarray(state, dtype=float)
            for memory in (_P_PREV, _OPENING_PREV, _HAVE_PREV, _HOME, _HOME_YAW, _HAVE_HOME):
                new[memory] = state[memory]
            rate = _opening_rate(state, opening)

        def enter(phase: Phase, index: int, *, grasp=None, z_close=0.0, z_target=0.0, placed=0):
            new[_STEP], new[_PHASE] = index, phase
            new[_Z_CLOSE], new[_Z_TARGET], new[_PLACED] = z_close, z_target, placed
            if grasp is not None:
                new[_P_OG], new[_YAW], new[_HAVE_GRASP] = grasp[0], grasp[1], 1
            return new

        held_index = self._held_step(p_WE, opening, object_poses, rate)
        if held_index is not None and self._at_destination(steps[held_index], object_poses):
            return enter(Phase.RELEASE, held_index)
        first = self._current_step(held_index, object_poses)
        held = held_index is not None
        if first > 0 and not held:
            previous = steps[first - 1]
            p_WP, R_WP = _pose_parts(object_poses[previous.object_name])
            lo_W, hi_W = _world_box(OBJECT_MODELS[previous.object_type], p_WP, R_WP)
            if (
                p_WE[2] < hi_W[2] + cfg.retreat_height
                and _xy_distance_to_box(p_WE, lo_W, hi_W) < cfg.beside_distance
            ):
                return enter(
                    Phase.RETREAT, first - 1, z_target=p_WE[2] + cfg.retreat_height, placed=1
                )
        if first == len(steps):
            return enter(Phase.DONE, first)
        step = steps[first]
        model = OBJECT_MODELS[step.object_type]
        p_WO, R_WO = _pose_parts(object_poses[step.object_name])
        if held:
            grasp = (R_WO.T @ (p_WE - p_WO), _yaw_of(R_WE[:, 0]))
            rest = rest_z.get(step.object_name)
            if rest is None or p_WO[2] - rest < cfg.min_lift:
                return enter(Phase.CLOSE, first, grasp=grasp)
            carry_bottom = self._carry_bottom(step, object_poses, rest)
            bottom_z = _world_box(model, p_WO, R_WO)[0][2]
            target_xy, _, _ = self._destination(step, object_poses)
            over = np.linalg.norm(p_WO[:2] - target_xy) < cfg.reentry_lower_radius
            if over and bottom_z < carry_bottom + cfg.position_tolerance:
                return enter(Phase.LOWER, first, grasp=grasp, z_close=rest)
            if bottom_z < carry_bottom - cfg.position_tolerance:
                return enter(Phase.LIFT, first, grasp=grasp, z_close=rest)
            return enter(Phase.CARRY, first, grasp=grasp, z_close=rest, z_target=carry_bottom)
        p_OG, f_O = self._plan_grasp(step, p_WO, R_WO, R_WE, object_poses)
        grasp = (p_OG, self._grasp_yaw(R_WE, R_WO @ f_O))
        p_WG = p_WO + R_WO @ p_OG
        hover_z = p_WG[2] + cfg.hover_height
        fingers_open = opening > cfg.held_max_opening or rate > cfg.opening_speed
        if fingers_open and self._in_descent(p_WE, R_WE, p_WG, grasp[1], cfg.descend_radius):
            return enter(Phase.DESCEND, first, grasp=grasp)
        if p_WE[2] < hover_z - cfg.low_margin and self._beside_an_object(p_WE, object_poses):
            return enter(Phase.RETREAT, first, z_target=hover_z)
        if first > 0 and new[_HAVE_HOME]:
            target_xy, _, _ = self._destination(steps[first - 1], object_poses)
            if np.linalg.norm(p_WE[:2] - target_xy) < cfg.home_radius:
                return enter(Phase.HOME, first)
        return enter(Phase.APPROACH, first, grasp=grasp)

    def inconsistency(
        self,
        state,
        X_WE,
        gripper_qpos,
        object_poses: Mapping,
        *,
        rest_z: Mapping[str, float] | None = None,
    ) -> str | None:
        """Why `state` no longer fits what is observed (then `reenter`), or None if it does.

        Looser than `reenter`'s choice, so that the expert's own path never trips it: the
        remembered plan step must be the one `reenter` would work on (or the one before it,
        while releasing or retreating from its placement; DONE: all placed); APPROACH and
        HOME must not hold the step's object; APPROACH must not be low beside an object outside
        the descent corridor, and its grasp must be within `replan_distance` and `replan_yaw`
        of a fresh plan; DESCEND must not close the fingers on the object and must keep the
        hand within `descend_keep_radius` of the grasp's x y (not more than `low_margin` below
        it); CLOSE must be within `descend_keep_radius` of the grasp; LIFT, CARRY and LOWER
        must hold the object; RETREAT must not carry it off (held and lifted), and after a
        placement the object must still be at its destination.
        """
        cfg = self.config
        p_WE, R_WE = _pose_parts(X_WE)
        opening = _opening(gripper_qpos)
        rest_z = rest_z or {}
        phase, index = self.phase(state), self.step_index(state)
        rate = _opening_rate(state, opening)
        held_index = self._held_step(p_WE, opening, object_poses, rate)
        first = self._current_step(held_index, object_poses)
        if phase == Phase.DONE:
            return None if first == len(self.plan.steps) else f"plan step {first} is undone"
        placing = phase == Phase.RELEASE or (phase == Phase.RETREAT and state[_PLACED] > 0)
        if first != index and not (placing and first == index + 1):
            return f"plan step {first} is the first undone, not {index}"
        step = self.plan.steps[index]
        p_WO, R_WO = _pose_parts(object_poses[step.object_name])
        holds = held_index == index
        rest = rest_z.get(step.object_name)
        lifted = holds and rest is not None and p_WO[2] - rest >= cfg.min_lift
        planned = self.planned_grasp(state)
        if planned is not None:
            p_WG, yaw = p_WO + R_WO @ planned[0], planned[1]
        elif phase in (Phase.DESCEND, Phase.CLOSE):
            return "no grasp planned"
        if phase in (Phase.APPROACH, Phase.HOME):
            if holds:
                return "the fingers hold the object"
            if phase == Phase.APPROACH:
                p_OG, f_O = self._plan_grasp(step, p_WO, R_WO, R_WE, object_poses)
                fresh_yaw = self._grasp_yaw(R_WE, R_WO @ f_O)
                if planned is None:  # planned at the next step: this is the plan
                    p_WG, yaw = p_WO + R_WO @ p_OG, fresh_yaw
                turned = abs(_wrap(2.0 * (fresh_yaw - yaw))) / 2.0  # the gripper's half turn
                if (
                    np.linalg.norm(p_WO + R_WO @ p_OG - p_WG) > cfg.replan_distance
                    or turned > cfg.replan_yaw
                ):
                    return "the planned grasp moved"
                low = p_WE[2] < p_WG[2] + cfg.hover_height - cfg.low_margin
                if (
                    low
                    and not self._in_descent(p_WE, R_WE, p_WG, yaw, cfg.descend_keep_radius)
                    and self._beside_an_object(p_WE, object_poses)
                ):
                    return "the hand is low beside an object"
        elif phase == Phase.DESCEND:
            if holds:
                return "the fingers close on the object"
            if not self._in_descent(p_WE, R_WE, p_WG, yaw, cfg.descend_keep_radius):
                return "the hand left the descent"
        elif phase == Phase.CLOSE:
            if np.linalg.norm(p_WE - p_WG) > cfg.descend_keep_radius:
                return "the hand left the grasp"
        elif phase in (Phase.LIFT, Phase.CARRY, Phase.LOWER):
            if not holds:
                return "the fingers lost the object"
        elif phase == Phase.RETREAT:
            if lifted:
                return "the fingers carry the object off"
            if (
                state[_PLACED] > 0
                and first == index
                and not self._at_destination(step, object_poses)
            ):
                return "the placed object left its destination"
        return None

    def _held_step(self, p_WE, opening: float, object_poses, opening_rate: float) -> int | None:
        """The plan step whose object the fingers close on, if any: partly closed and not
        parting (`opening_rate`, m per tick, at most opening_speed), the grip site in the
        object's box grown by hold_margin (of several, the box whose centre is nearest)."""
        cfg = self.config
        if not cfg.min_opening < opening < cfg.held_max_opening or opening_rate > cfg.opening_speed:
            return None
        held, nearest = None, np.inf
        for index, step in enumerate(self.plan.steps):
            lo_W, hi_W = _world_box(
                OBJECT_MODELS[step.object_type], *_pose_parts(object_poses[step.object_name])
            )
            inside = np.all(p_WE > lo_W - cfg.hold_margin) and np.all(p_WE < hi_W + cfg.hold_margin)
            distance = np.linalg.norm(p_WE - (lo_W + hi_W) / 2.0)
            if inside and distance < nearest:
                held, nearest = index, distance
        return held

    def _at_destination(self, step: PickPlaceStep, object_poses) -> bool:
        """Whether the step's object is over its destination and down on it (held or not)."""
        cfg = self.config
        p_WO, R_WO = _pose_parts(object_poses[step.object_name])
        lo_W, _ = _world_box(OBJECT_MODELS[step.object_type], p_WO, R_WO)
        target_xy, support_z, _ = self._destination(step, object_poses)
        return bool(
            np.linalg.norm(p_WO[:2] - target_xy) < cfg.placed_xy_tolerance
            and lo_W[2] < support_z + cfg.placed_z_tolerance
        )

    def _current_step(self, held_index: int | None, object_poses) -> int:
        """The plan step to work on: the one whose object the fingers hold, else the first whose
        object is not on its destination (len(plan.steps): every object is)."""
        if held_index is not None:
            return held_index
        for index, step in enumerate(self.plan.steps):
            if not self._at_destination(step, object_poses):
                return index
        return len(self.plan.steps)

    def _in_descent(self, p_WE, R_WE, p_WG, yaw: float, radius: float) -> bool:
        """The hand within `radius` of the grasp's x y, between `low_margin` below the grasp and
        `low_margin` above the hover point, fingers within descend_yaw_tolerance."""
        cfg = self.config
        yaw_error = abs(_rotation_vector(_rotation_down(yaw) @ R_WE.T)[2])
        return bool(
            np.linalg.norm(p_WE[:2] - p_WG[:2]) < radius
            and p_WG[2] - cfg.low_margin < p_WE[2] < p_WG[2] + cfg.hover_height + cfg.low_margin
            and yaw_error < cfg.descend_yaw_tolerance
        )

    def _beside_an_object(self, p_WE, object_poses) -> bool:
        """Whether the hand is within beside_distance (x y) of a known object's box and lower
        than its top plus hover_height."""
        cfg = self.config
        for name, X_WO in object_poses.items():
            model = OBJECT_MODELS.get(_type_of(name))
            if model is None:
                continue
            lo_W, hi_W = _world_box(model, *_pose_parts(X_WO))
            if p_WE[2] < hi_W[2] + cfg.hover_height and (
                _xy_distance_to_box(p_WE, lo_W, hi_W) < cfg.beside_distance
            ):
                return True
        return False

    # ------------------------------------------------------------------ geometry

    def _hand_conflicts(self, p_WG, u_W, boxes) -> int:
        """How many of `boxes` (world boxes (lo_W, hi_W)) the hand at grasp point p_WG with
        finger axis u_W would touch, give or take a margin: the fingers (a rectangle
        `finger_half_span` x `finger_half_width` about the grasp point) reach down to the
        fingertips, the hand (`hand_half_length` x `hand_half_width`) down to
        `hand_above_site` above the grip site."""
        cfg = self.config
        parts = (
            (
                cfg.finger_half_span + cfg.finger_margin,
                cfg.finger_half_width + cfg.finger_margin,
                p_WG[2] - cfg.fingertip_below_site,
            ),
            (
                cfg.hand_half_length + cfg.hand_margin,
                cfg.hand_half_width + cfg.hand_margin,
                p_WG[2] + cfg.hand_above_site,
            ),
        )
        conflicts = 0
        for lo_W, hi_W in boxes:
            conflicts += any(
                hi_W[2] > lowest_z
                and _rectangle_overlaps_box(p_WG[:2], u_W[:2], length, width, lo_W, hi_W)
                for length, width, lowest_z in parts
            )
        return conflicts

    def _rim_side(self, step, model, p_WO, R_WO, grasp_z, object_poses) -> np.ndarray:
        """The radial direction u_W (horizontal unit vector) of a rim grasp.

        Preferred: the side of the wall facing the robot (`rim_side_W`); the hand, 20 cm long
        along the finger axis, then lies radially over the object instead of sticking out
        sideways, where it hit the cabinet next to the goal-suite plate (measured). Sides where
        the hand would touch something, at the pick (the goal suite's wine bottle) or where
        the object will be released, come last.
        """
        spec = model.grasp
        preferred = np.array(self.config.rim_side_W, dtype=float)
        if spec.directions_O:
            candidates = [R_WO @ np.array(d) for d in spec.directions_O]
        else:  # rotationally symmetric: any side of the wall
            candidates = [_rot_z(angle) @ preferred for angle in _RIM_SIDE_ANGLES]
        candidates = [
            np.array([c[0], c[1], 0.0]) / max(np.linalg.norm(c[:2]), 1e-9) for c in candidates
        ]
        destination = step.destination
        centre_W = p_WO + R_WO @ np.array(spec.centre_O)
        lo_W, _ = _world_box(model, p_WO, R_WO)
        target_xy, support_z, _ = self._destination(step, object_poses)
        # The grasp point when the object is released over the destination.
        place_shift = np.array(
            [*(target_xy - p_WO[:2]), support_z + self.config.release_clearance - lo_W[2]]
        )
        pick_boxes, place_boxes = [], []
        for name, X_WN in object_poses.items():
            neighbour = OBJECT_MODELS.get(_type_of(name))
            if name == step.object_name or neighbour is None:
                continue
            box = _world_box(neighbour, *_pose_parts(X_WN))
            pick_boxes.append(box)
            if name != destination.anchor:
                place_boxes.append(box)
        for name, box in self.fixture_boxes.items():
            pick_boxes.append(box)
            if name != destination.anchor:
                place_boxes.append(box)

        def score(u):
            p_WG = np.array([*(centre_W[:2] + spec.radius * u[:2]), grasp_z])
            conflicts = self._hand_conflicts(p_WG, u, pick_boxes) + self._hand_conflicts(
                p_WG + place_shift, u, place_boxes
            )
            return conflicts, -float(np.dot(u, preferred))

        return min(candidates, key=score)

    def _plan_grasp(self, step: PickPlaceStep, p_WO, R_WO, R_WE, object_poses):
        """A grasp point p_OG and finger axis f_O in the object frame, for the object now."""
        model = OBJECT_MODELS[step.object_type]
        spec = model.grasp
        finger_W = R_WE[:, 0]
        # Keep the fingertips off the surface the object stands on.
        min_site_above_bottom = self.config.fingertip_clearance + self.config.fingertip_below_site
        lo_W, hi_W = _world_box(model, p_WO, R_WO)
        top_z = hi_W[2]
        if spec.style == "top":
            centre_O = (np.array(model.lo_O) + np.array(model.hi_O)) / 2.0
            p_WG = p_WO + R_WO @ centre_O
            # Fingers across the shorter horizontal side: of the object axes that lie
            # (roughly) horizontal, the one with the smallest extent.
            extents = np.array(model.hi_O) - np.array(model.lo_O)
            horizontal = [i for i in range(3) if abs(R_WO[2, i]) < 0.7]
            horizontal.sort(key=lambda i: extents[i])
            axis = horizontal[0]
            if len(horizontal) > 1 and extents[horizontal[1]] - extents[axis] < 0.01:
                # Nearly square footprint: keep whichever axis needs the least turning.
                axis = max(horizontal[:2], key=lambda i: abs(np.dot(R_WO[:2, i], finger_W[:2])))
            f_W = R_WO[:, axis].copy()
            grasp_z = top_z - spec.depth
        else:
            centre_W = p_WO + R_WO @ np.array(spec.centre_O)
            grasp_z = max(top_z - spec.depth, lo_W[2] + min_site_above_bottom)
            u = self._rim_side(step, model, p_WO, R_WO, grasp_z, object_poses)
            p_WG = centre_W + spec.radius * u
            f_W = u
        grasp_z = max(grasp_z, lo_W[2] + min_site_above_bottom)
        p_WG = np.array([p_WG[0], p_WG[1], grasp_z])
        return R_WO.T @ (p_WG - p_WO), R_WO.T @ f_W

    @staticmethod
    def _grasp_yaw(R_WE, f_W) -> float:
        """Finger-axis yaw for a grasp across f_W: of yaw and yaw + pi (the gripper is
        symmetric under a half turn), the one nearer the current yaw."""
        yaw = _yaw_of(f_W)
        if abs(_wrap(yaw - _yaw_of(R_WE[:, 0]))) > math.pi / 2:
            yaw = _wrap(yaw + math.pi)
        return yaw

    def _destination(self, step: PickPlaceStep, object_poses):
        """(target x y, resting z, clearance z) for the step's destination, now."""
        destination = step.destination
        if destination.kind == "fixture_region":
            target = self.fixed_targets[destination.name]
            return np.array(target.p_W[:2]), target.support_z, target.clear_z
        model = OBJECT_MODELS[destination.anchor_type]
        p_WD, R_WD = _pose_parts(object_poses[destination.anchor])
        lo_W, hi_W = _world_box(model, p_WD, R_WD)
        # LIBERO's On/In compare body origins; the region of the basket is centred on it.
        return np.array(p_WD[:2]), lo_W[2] + model.support_height, hi_W[2]

    def _carry_bottom(self, step: PickPlaceStep, object_poses, z_close: float) -> float:
        """The height LIFT raises the object's bottom to (and CARRY keeps it at), for an object
        whose origin was at `z_close` when the fingers closed: clear the destination, rise
        lift_height above the lower of the start and the destination, and at least lift_off
        above the start (an object picked from up high, a cabinet top or a stove, is not hoisted
        further into the arm's awkward reach)."""
        cfg = self.config
        p_WO, R_WO = _pose_parts(object_poses[step.object_name])
        bottom_z = _world_box(OBJECT_MODELS[step.object_type], p_WO, R_WO)[0][2]
        _, support_z, clear_z = self._destination(step, object_poses)
        start_bottom = z_close + (bottom_z - p_WO[2])
        return max(
            clear_z + cfg.carry_clearance,
            min(start_bottom, support_z) + cfg.lift_height,
            start_bottom + cfg.lift_off,
        )

    # ------------------------------------------------------------------ control

    def _translation(self, error, speed) -> np.ndarray:
        command = (
            self.config.position_gain * np.asarray(error) / self.config.scaling.max_translation
        )
        return np.clip(command, -speed, speed)

    def _rotation(self, R_target, R_WE) -> np.ndarray:
        rotvec = _rotation_vector(R_target @ R_WE.T)
        command = self.config.rotation_gain * rotvec / self.config.scaling.max_rotation
        return np.clip(command, -1.0, 1.0)

    def step(self, state, X_WE, gripper_qpos, object_poses: Mapping):
        """(action, next_state) for one tick; pure: neither argument is modified."""
        cfg = self.config
        state = np.array(state, dtype=float)
        if state.shape != (STATE_SIZE,):
            raise ValueError(f"state must have shape ({STATE_SIZE},), got {state.shape}")
        p_WE, R_WE = _pose_parts(X_WE)
        gripper_qpos = np.asarray(gripper_qpos, dtype=float)
        opening = float(gripper_qpos[0] - gripper_qpos[1])

        # Motion bookkeeping, shared by all phases.
        have_prev = state[_HAVE_PREV] > 0
        moved = np.linalg.norm(p_WE - state[_P_PREV]) if have_prev else np.inf
        stall = state[_STALL] + 1 if moved < cfg.stall_speed else 0
        opening_rate = abs(opening - state[_OPENING_PREV]) if have_prev else np.inf
        nxt = state.copy()
        nxt[_P_PREV] = p_WE
        nxt[_STALL] = stall
        nxt[_OPENING_PREV] = opening
        nxt[_HAVE_PREV] = 1
        if state[_HAVE_HOME] == 0:
            nxt[_HOME], nxt[_HOME_YAW], nxt[_HAVE_HOME] = p_WE, _yaw_of(R_WE[:, 0]), 1
        nxt[_TICKS] = state[_TICKS] + 1
        ticks = int(state[_TICKS])

        def go(phase: Phase):
            nxt[_PHASE] = phase
            nxt[_TICKS] = 0
            nxt[_STALL] = 0
            nxt[_INTEGRAL] = 0.0

        action = np.zeros(ACTION_SIZE)
        phase = self.phase(state)
        if phase == Phase.DONE:
            action[GRIPPER_INDEX] = GRIPPER_OPEN
            return action, nxt

        step = self.plan.steps[int(state[_STEP])]
        model = OBJECT_MODELS[step.object_type]
        p_WO, R_WO = _pose_parts(object_poses[step.object_name])
        if phase == Phase.HOME:
            p_OG, yaw = np.zeros(3), nxt[_HOME_YAW]
        elif state[_HAVE_GRASP] == 0:
            p_OG, f_O = self._plan_grasp(step, p_WO, R_WO, R_WE, object_poses)
            yaw = self._grasp_yaw(R_WE, R_WO @ f_O)
            nxt[_P_OG], nxt[_YAW], nxt[_HAVE_GRASP] = p_OG, yaw, 1
        else:
            p_OG, yaw = state[_P_OG], state[_YAW]
        p_WG = p_WO + R_WO @ p_OG
        R_target = _rotation_down(yaw)
        yaw_error = abs(_rotation_vector(R_target @ R_WE.T)[2])
        target_xy, support_z, _ = self._destination(step, object_poses)
        lo_W, _ = _world_box(model, p_WO, R_WO)
        bottom_z = lo_W[2]

        def failed_grasp():
            nxt[_ATTEMPTS] = state[_ATTEMPTS] + 1
            if nxt[_ATTEMPTS] >= cfg.max_grasp_attempts:
                go(Phase.DONE)  # give up: stand still rather than flail
            else:
                nxt[_Z_TARGET] = p_WE[2] + cfg.retreat_height
                nxt[_PLACED] = 0
                go(Phase.RETREAT)

        gripper = GRIPPER_OPEN
        p_target = p_WE.copy()
        speed = cfg.fast_speed
        if phase == Phase.APPROACH:
            hover = p_WG + np.array([0.0, 0.0, cfg.hover_height])
            p_target = hover
            error = hover - p_WE
            if (
                np.linalg.norm(error[:2]) < cfg.position_tolerance
                and abs(error[2]) < 2 * cfg.position_tolerance
                and yaw_error < cfg.yaw_tolerance
            ) or ticks >= cfg.phase_timeout:
                go(Phase.DESCEND)
        elif phase == Phase.DESCEND:
            p_target = p_WG
            speed = cfg.slow_speed
            error = p_WG - p_WE
            # Blocked (fingers on the table or the object) only counts near the grasp height: at
            # the edge of its reach the arm also crawls, far above it.
            blocked = stall >= cfg.stall_ticks and abs(error[2]) < cfg.blocked_zone
            if np.linalg.norm(error) < cfg.fine_tolerance or blocked or ticks >= cfg.phase_timeout:
                go(Phase.CLOSE)
        elif phase == Phase.CLOSE:
            p_target = p_WG
            speed = cfg.slow_speed
            gripper = GRIPPER_CLOSE
            settled = ticks >= 4 and opening_rate < 2e-4
            if settled or ticks >= cfg.close_ticks:
                nxt[_Z_CLOSE] = p_WO[2]
                go(Phase.LIFT)
        elif phase == Phase.LIFT:
            gripper = GRIPPER_CLOSE
            carry_bottom = self._carry_bottom(step, object_poses, state[_Z_CLOSE])
            p_target = np.array([p_WE[0], p_WE[1], p_WE[2] + (carry_bottom - bottom_z)])
            risen = p_WO[2] - state[_Z_CLOSE]
            if ticks >= 3 and (opening < cfg.min_opening or (ticks >= 8 and risen < cfg.min_lift)):
                failed_grasp()
            elif bottom_z > carry_bottom - cfg.position_tolerance or ticks >= cfg.phase_timeout:
                nxt[_Z_TARGET] = carry_bottom
                go(Phase.CARRY)
        elif phase in (Phase.CARRY, Phase.LOWER):
            gripper = GRIPPER_CLOSE
            if np.linalg.norm(p_WG - p_WE) > cfg.drop_distance or opening < cfg.min_opening:
                failed_grasp()
            elif phase == Phase.CARRY:
                object_error = np.array([*(target_xy - p_WO[:2]), state[_Z_TARGET] - bottom_z])
                p_target = p_WE + object_error
                if (
                    np.linalg.norm(object_error[:2]) < cfg.place_xy_tolerance
                    and abs(object_error[2]) < 2 * cfg.position_tolerance
                ) or ticks >= cfg.phase_timeout:
                    go(Phase.LOWER)
            else:
                speed = cfg.slow_speed
                release_bottom = support_z + cfg.release_clearance
                object_error = np.array([*(target_xy - p_WO[:2]), release_bottom - bottom_z])
                p_target = p_WE + object_error
                # Blocked at any height: the object (or the 20 cm long hand, on a basket rim)
                # rests on something; release there, the object drops the rest of the way.
                blocked = stall >= cfg.stall_ticks
                if (
                    (
                        abs(object_error[2]) < cfg.fine_tolerance
                        and np.linalg.norm(object_error[:2]) < cfg.place_xy_tolerance
                    )
                    or blocked
                    or ticks >= cfg.phase_timeout
                ):
                    go(Phase.RELEASE)
        elif phase == Phase.RELEASE:
            gripper = GRIPPER_OPEN
            if ticks >= cfg.release_ticks:
                nxt[_Z_TARGET] = p_WE[2] + cfg.retreat_height
                nxt[_PLACED] = 1
                go(Phase.RETREAT)
        elif phase == Phase.RETREAT:
            gripper = GRIPPER_OPEN
            p_target = np.array([p_WE[0], p_WE[1], state[_Z_TARGET]])
            if (
                abs(state[_Z_TARGET] - p_WE[2]) < cfg.position_tolerance
                or ticks >= cfg.retreat_timeout
            ):
                if state[_PLACED]:  # placed: next step
                    nxt[_ATTEMPTS] = 0
                    nxt[_PLACED] = 0
                    nxt[_STEP] = state[_STEP] + 1
                    nxt[_HAVE_GRASP] = 0
                    # Another object: first back to the start. Going straight on from the last
                    # placement left the redundant arm folded into its joint limits (wrist,
                    # elbow) for objects close to the base (measured: LIVING_ROOM_SCENE1/2).
                    go(Phase.DONE if nxt[_STEP] >= len(self.plan.steps) else Phase.HOME)
                else:  # a failed grasp: try again with a freshly planned grasp
                    nxt[_HAVE_GRASP] = 0
                    go(Phase.APPROACH)
        elif phase == Phase.HOME:
            p_target = nxt[_HOME]
            home_error = np.linalg.norm(p_target - p_WE)
            if (home_error < 2 * cfg.position_tolerance and yaw_error < cfg.yaw_tolerance) or (
                ticks >= cfg.home_timeout
            ):
                go(Phase.APPROACH)

        error = p_target - p_WE
        integral = state[_INTEGRAL]
        if nxt[_PHASE] == state[_PHASE]:  # the phase goes on: integrate, with anti-windup
            limit = cfg.integral_limit / max(cfg.integral_gain, 1e-9)
            # Only near the target: integrating a long saturated travel winds up and overshoots.
            near = np.abs(error) < cfg.integral_zone
            nxt[_INTEGRAL] = np.where(near, np.clip(integral + error, -limit, limit), 0.0)
        action[0:3] = self._translation(error + cfg.integral_gain * integral, speed)
        action[3:6] = self._rotation(R_target, R_WE)
        action[GRIPPER_INDEX] = gripper
        return action, nxt


class ExpertLabeller:
    """The scripted expert as the labeller of states it did not reach itself (DAgger).

    Fed every tick of an episode that something else drives (a learned policy, through a
    safety filter), `label` gives the action the expert would take from the observed state.
    It keeps the expert's state along the episode as if the expert had acted, and re-enters
    (`ScriptedExpert.reenter`) whenever `ScriptedExpert.inconsistency` finds that state no
    longer fits the observation: on the expert's own path it never does, so the labels are the
    expert's own actions. Besides the expert's state it remembers where each object last rested
    (its origin height while not held and not moving by more than `rest_speed` per tick), so
    that re-entry can tell a lifted object from one on the table. `reentry=False` starts from
    the initial state and keeps the remembered state whatever happens (the plain expert,
    stepped along someone else's path).
    """

    def __init__(self, expert: ScriptedExpert, *, reentry: bool = True, rest_speed: float = 0.002):
        self.expert = expert
        self.reentry = reentry
        self.rest_speed = rest_speed
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next `label` re-enters from what it observes."""
        self.state: np.ndarray | None = None
        self.rest_z: dict[str, float] = {}
        self.reentries = 0  # re-entries after the first tick
        self.reasons: list[str] = []  # why, one per re-entry
        self.labelled_phase: Phase | None = None  # the phase the last label was taken in
        self._z_prev: dict[str, float] = {}

    def label(self, X_WE, gripper_qpos, object_poses: Mapping) -> np.ndarray:
        """The expert's action for this observation (one 20 Hz tick)."""
        expert = self.expert
        p_WE, _ = _pose_parts(X_WE)
        opening = _opening(gripper_qpos)
        rate = 0.0 if self.state is None else _opening_rate(self.state, opening)
        held = expert._held_step(p_WE, opening, object_poses, rate)
        for index, step in enumerate(expert.plan.steps):
            name = step.object_name
            z = float(_pose_parts(object_poses[name])[0][2])
            still = name in self._z_prev and abs(z - self._z_prev[name]) < self.rest_speed
            if (still or name not in self.rest_z) and index != held:
                self.rest_z[name] = z
            self._z_prev[name] = z
        if self.state is None:
            self.state = (
                expert.reenter(X_WE, gripper_qpos, object_poses, rest_z=self.rest_z)
                if self.reentry
                else expert.initial_state()
            )
        elif self.reentry:
            reason = expert.inconsistency(
                self.state, X_WE, gripper_qpos, object_poses, rest_z=self.rest_z
            )
            if reason is not None:
                self.reentries += 1
                self.reasons.append(f"{expert.phase(self.state).name}: {reason}")
                self.state = expert.reenter(
                    X_WE, gripper_qpos, object_poses, state=self.state, rest_z=self.rest_z
                )
        self.labelled_phase = expert.phase(self.state)
        action, self.state = expert.step(self.state, X_WE, gripper_qpos, object_poses)
        return action
