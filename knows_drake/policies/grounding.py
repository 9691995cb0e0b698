"""Grounding labels: where each object of a scene appears in each camera, for co-training the
house VLA to locate named objects (as pi0.5 is co-trained on vision-language data).

Objects of a task, in a fixed order: the BDDL (:objects ...) in declaration order, then the
(:fixtures ...) except the table and the floor (stoves, cabinets and racks are destinations),
at most MAX_OBJECTS. Each has a query, its natural name (the BDDL type with spaces:
"akita_black_bowl" -> "akita black bowl"), and a role in the task's pick-and-place plan:
"target" (an object the plan moves), "destination" (what it is put on or in), "obstacle"
(none in the obstacle-free demonstrations) or "distractor" (everything else).

Labels are projections, not renders: per object and camera, the object's geometry points
(its collision geoms' vertices, box corners and samples; reading the visual meshes costs 50
times more) through the camera's pinhole, normalised to [0, 1] of the image width and height
(0 = left/top edge, 1 = right/bottom edge of the upright image):
LABEL_FIELDS = [u, v] of the centre of the points' world bounding box, [u_min, v_min, u_max,
v_max] of the projected points' box (clipped to the image), and in_view (1.0 when the centre is
in front of the camera and inside the image). Occlusion is not modelled: an object hidden
behind the gripper is still "in view". The dataset feature GROUNDING_KEY holds a frame's
labels flattened from (MAX_OBJECTS, len(CAMERAS), len(LABEL_FIELDS)), zeros past the task's
objects; the object lists travel in the recording's knows_drake_demos.json, per instruction.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from knows_drake.values import AGENTVIEW, WRIST

GROUNDING_KEY = "observation.grounding"
MAX_OBJECTS = 12  # the largest demo scene has 8 objects and 3 fixtures
CAMERAS = (AGENTVIEW, WRIST)  # label order: agent view, then wrist
LABEL_FIELDS = ("u", "v", "u_min", "v_min", "u_max", "v_max", "in_view")
ROLES = ("target", "destination", "obstacle", "distractor")
_NOT_GROUNDED_FIXTURES = re.compile(r"table|floor")  # the support, visible everywhere


@dataclass(frozen=True)
class GroundingObjects:
    """The objects one task's grounding labels are about, in label order."""

    names: tuple[str, ...]  # BDDL instance names, e.g. "akita_black_bowl_1"
    queries: tuple[str, ...]  # what a grounding query calls each, e.g. "akita black bowl"
    roles: tuple[str, ...]  # one of ROLES each

    def __post_init__(self):
        if not len(self.names) == len(self.queries) == len(self.roles):
            raise ValueError("names, queries and roles must have one entry per object")
        if len(self.names) > MAX_OBJECTS:
            raise ValueError(f"{len(self.names)} objects; labels hold at most {MAX_OBJECTS}")
        unknown = set(self.roles) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown role(s) {sorted(unknown)}; roles are {ROLES}")

    def index(self, query: str) -> list[int]:
        """Label indices of the objects a query names (several where instances share a name,
        e.g. two black bowls); ValueError for a query naming no object of the task."""
        matches = [i for i, q in enumerate(self.queries) if q == natural_name(query)]
        if not matches:
            raise ValueError(f"no object called {query!r} here; the objects are {self.queries}")
        return matches

    def to_json(self) -> dict:
        return {"names": list(self.names), "queries": list(self.queries), "roles": list(self.roles)}

    @classmethod
    def from_json(cls, record: dict) -> GroundingObjects:
        return cls(tuple(record["names"]), tuple(record["queries"]), tuple(record["roles"]))


def natural_name(bddl_type: str) -> str:
    """ "akita_black_bowl" -> "akita black bowl" (lower case, words joined by single spaces)."""
    return " ".join(re.findall(r"[a-z0-9]+", bddl_type.lower().replace("_", " ")))


def grounding_objects(bddl_file, obstacles=()) -> GroundingObjects:
    """A task's objects with their queries and roles, from its BDDL file (the scripted expert's
    plan gives the targets and destinations; `obstacles` names objects placed as obstacles)."""
    # lazy: the plan parser is only needed by recordings with grounding
    from knows_drake.benchmark.bddl import bddl_symbols
    from knows_drake.policies.scripted_expert import derive_plan

    symbols = bddl_symbols(Path(bddl_file).read_text())
    plan = derive_plan(bddl_file)
    targets = {step.object_name for step in plan.steps}
    destinations = {step.destination.anchor for step in plan.steps}
    typed = list(symbols.objects.items()) + [
        (name, kind)
        for name, kind in symbols.fixtures.items()
        if not _NOT_GROUNDED_FIXTURES.search(kind)
    ]
    names, queries, roles = [], [], []
    for name, kind in typed[:MAX_OBJECTS]:
        names.append(name)
        queries.append(natural_name(kind))
        if name in targets:
            roles.append("target")
        elif name in destinations:
            roles.append("destination")
        elif name in obstacles:
            roles.append("obstacle")
        else:
            roles.append("distractor")
    return GroundingObjects(tuple(names), tuple(queries), tuple(roles))


def project_points(camera, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (normalised image coordinates (N, 2) in [0, 1] across the upright
    image, depth along the optical axis (N,)); `camera` is a CameraInfo."""
    R_WC = np.asarray(camera.X_WC.rotation, dtype=float)
    p_C = (np.asarray(p_W, dtype=float) - np.asarray(camera.X_WC.translation)) @ R_WC
    z = p_C[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    K = np.asarray(camera.K)
    u = K[0, 0] * p_C[:, 0] / safe + K[0, 2]  # pixel centres at integers
    v = K[1, 1] * p_C[:, 1] / safe + K[1, 2]
    return np.stack([(u + 0.5) / camera.width, (v + 0.5) / camera.height], -1), z


def object_label(camera, p_W: np.ndarray) -> np.ndarray:
    """LABEL_FIELDS of one object (its geometry points p_W, (N, 3)) in one camera."""
    centre = 0.5 * (p_W.min(0) + p_W.max(0))
    (uv,), (z,) = project_points(camera, centre[None])
    label = np.zeros(len(LABEL_FIELDS), dtype=np.float32)
    in_view = z > 0 and bool(np.all((uv >= 0.0) & (uv <= 1.0)))
    points, depth = project_points(camera, p_W)
    front = points[depth > 0]
    if len(front):
        label[2:4] = np.clip(front.min(0), 0.0, 1.0)
        label[4:6] = np.clip(front.max(0), 0.0, 1.0)
    label[:2] = uv if z > 0 else 0.0
    label[6] = float(in_view)
    return label


def grounding_labels(scene, objects: GroundingObjects) -> np.ndarray:
    """The flattened (MAX_OBJECTS * len(CAMERAS) * len(LABEL_FIELDS),) float32 labels of
    `objects` in `scene` now (zeros past its objects)."""
    labels = np.zeros((MAX_OBJECTS, len(CAMERAS), len(LABEL_FIELDS)), dtype=np.float32)
    cameras = [scene.camera_info(camera) for camera in CAMERAS]
    for i, name in enumerate(objects.names):
        p_W = scene.geometry_points(name)
        for c, camera in enumerate(cameras):
            labels[i, c] = object_label(camera, p_W)
    return labels.reshape(-1)


def unflatten(labels):
    """(..., MAX_OBJECTS * cameras * fields) -> (..., MAX_OBJECTS, cameras, fields) (numpy or
    torch)."""
    return labels.reshape(*labels.shape[:-1], MAX_OBJECTS, len(CAMERAS), len(LABEL_FIELDS))


def grounding_feature() -> dict:
    """The LeRobotDataset feature spec of GROUNDING_KEY."""
    size = MAX_OBJECTS * len(CAMERAS) * len(LABEL_FIELDS)
    names = [
        f"{i}.{camera}.{field}"
        for i in range(MAX_OBJECTS)
        for camera in ("agentview", "wrist")
        for field in LABEL_FIELDS
    ]
    return {"dtype": "float32", "shape": (size,), "names": names}


DEMOS_RECORD = "knows_drake_demos.json"


def recorded_grounding_objects(root) -> dict[str, GroundingObjects]:
    """instruction -> GroundingObjects of a recording made with grounding labels; ValueError for
    one made without."""
    path = Path(root) / DEMOS_RECORD
    record = json.loads(path.read_text()) if path.is_file() else {}
    if not record.get("grounding"):
        raise ValueError(
            f"{root} has no grounding labels; record it with `--grounding` "
            "(python -m knows_drake.policies.demos)"
        )
    return {task: GroundingObjects.from_json(r) for task, r in record["grounding"].items()}
