"""MeshcatFilterDrawing: what the safety filter sees and does at one tick, drawn in Meshcat.

The LIBERO physics lives in MuJoCo, so Meshcat shows the filter's own world: the end-effector
ellipsoid R, every tracked (or snapshot) object ellipsoid coloured by its role this tick, the
filter's own hyperplane of each barrier near its limit (the virtual normal it carries, as its
status reports it), and the nominal and filtered translation actions as arrows from the end
effector.

Meshcat tree (all under `prefix`, default "/knows"):
    body/<part>/shape/{free,stopped}         the robot body the filter protects (its parts, or
                                              "end_effector": R); "stopped" in emergency stop
    objects/<label>/shape/{target,destination,obstacle,spared}
    planes/<label>/{active,inactive}          a thin square patch on the hyperplane
    actions/{nominal,filtered}/{shaft,head}
    scene/table, scene/<object>               context: the table top, each object's ground-truth
                                              points (SetSceneGeometry) moved by object_poses
Shapes are unit spheres scaled by a "scale" property and roles are children toggled by
"visible", so a recording (Meshcat.StartRecording) animates all of it: Meshcat animations carry
transforms and properties but not new objects.

knows_drake.systems.meshcat_visualizer.EpisodeMeshcatVisualizer draws with it from its input
ports (a publisher in the diagram); knows_drake.visualization.meshcat_episode beside a built
diagram, from a DiagramProbe.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatCone, Rgba, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.perception import PointCloud

from knows_drake.cbf import CbfQp, CbfQpConfig
from knows_drake.geometry import Ellipsoid
from knows_drake.visualization.probe import FilterView
from knows_drake.visualization.roles import ROLE_RGBA, ROLES, object_roles

ROLE_COLORS = {role: Rgba(*rgba) for role, rgba in ROLE_RGBA.items()}
_EE_COLORS = {"free": Rgba(0.95, 0.75, 0.1, 0.6), "stopped": Rgba(1.0, 0.0, 0.6, 0.8)}
_PLANE_COLORS = {"active": Rgba(1.0, 0.45, 0.0, 0.8), "inactive": Rgba(0.8, 0.8, 0.8, 0.35)}
_ACTION_COLORS = {"nominal": Rgba(0.2, 0.4, 1.0, 1.0), "filtered": Rgba(0.1, 0.8, 0.2, 1.0)}


def separating_point(robot: Ellipsoid, obstacle: Ellipsoid, n: np.ndarray) -> np.ndarray:
    """The midpoint of the two support points along unit n (n points from O towards R): the
    plane n.x = n.p through it lies halfway between the ellipsoids' tangent planes."""
    Q_R, Q_O = robot.shape_matrix, obstacle.shape_matrix
    p_O = obstacle.center + Q_O @ n / np.sqrt(n @ Q_O @ n)
    p_R = robot.center - Q_R @ n / np.sqrt(n @ Q_R @ n)
    return 0.5 * (p_O + p_R)


class MeshcatFilterDrawing:
    """Draws FilterViews (one per tick) into a Meshcat, recorded when Meshcat records.

    Roles, first match wins: obstacle (in the filter's obstacles), target (the estimator's
    target, else the task's target object), destination (the task's), spared (tracked, not an
    obstacle). The task's objects and the scene's shapes are display settings
    (`SetTaskObjects`, `SetSceneGeometry`), like the Meshcat itself.

    Hyperplanes: for every obstacle whose barrier value is below `plane_range` metres, the
    hyperplane the filter used this tick between it and the robot part nearest it
    (FilterStatus.plane: the normal the filter carries for that (part, obstacle) pair, refined
    at the current pose, through the point halfway between the two tangent planes), drawn
    "active" when its row is tight at the QP's solution; none where the status carries no plane
    (an emergency stop on invalid input). Arrows: the commanded per-step motion times
    `arrow_scale`.
    """

    def __init__(
        self,
        meshcat: Meshcat,
        *,
        filter_config: CbfQpConfig | None = None,
        prefix: str = "/knows",
        plane_range: float = 0.08,
        plane_size: float = 0.12,
        arrow_scale: float = 4.0,
    ):
        self._meshcat = meshcat
        self._qp_shape = CbfQp(filter_config or CbfQpConfig())  # only its end-effector shape
        self._max_translation = self._qp_shape.config.max_translation
        self._prefix = prefix.rstrip("/")
        self._plane_range = float(plane_range)
        self._plane_size = float(plane_size)
        self._arrow_scale = float(arrow_scale)
        self._task_objects: tuple[str | None, str | None] = (None, None)
        self._drawn: set[str] = set()  # labels whose Meshcat objects exist
        self._recording_start = None  # first time drawn since Reset (new paths hide before)
        self._created = False  # the arrows exist
        self._body_parts: set[str] = set()  # robot-body ellipsoids drawn
        self._scene_labels: tuple[str, ...] = ()  # objects drawn as context point clouds

    @property
    def meshcat(self) -> Meshcat:
        return self._meshcat

    @property
    def prefix(self) -> str:
        return self._prefix

    def SetTaskObjects(self, target: str | None = None, destination: str | None = None) -> None:
        """The task's target object and destination (display only)."""
        self._task_objects = (target, destination)

    def Reset(self) -> None:
        """Deletes everything drawn (e.g. before a new episode)."""
        self._meshcat.Delete(self._prefix)
        self._drawn.clear()
        self._recording_start = None
        self._created = False
        self._body_parts.clear()
        self._scene_labels = ()

    def SetSceneGeometry(
        self,
        points_O: Mapping[str, np.ndarray],
        table_top: tuple[np.ndarray, np.ndarray] | None = None,
        *,
        point_size: float = 0.004,
    ) -> None:
        """Context for the eye (display only): each object's points in its own frame O, (N, 3),
        drawn where object_poses puts it, and a table top given as (lower corner, upper corner)
        in W."""
        m = self._meshcat
        for label, points in points_O.items():
            cloud = PointCloud(len(points))
            cloud.mutable_xyzs()[:] = np.asarray(points, dtype=float).T
            m.SetObject(self._path("scene", label), cloud, point_size, Rgba(0.35, 0.3, 0.25, 1.0))
        self._scene_labels = tuple(points_O)
        if table_top is not None:
            lower, upper = (np.asarray(x, dtype=float) for x in table_top)
            m.SetObject(self._path("scene", "table"), Box(*(upper - lower)),
                        Rgba(0.82, 0.74, 0.62, 1.0))  # fmt: skip
            m.SetTransform(self._path("scene", "table"), RigidTransform((lower + upper) / 2))

    # ------------------------------------------------------------------ drawing helpers

    def _path(self, *parts: str) -> str:
        return "/".join((self._prefix, *parts))

    def _create_static(self) -> None:
        m = self._meshcat
        for name, color in _ACTION_COLORS.items():
            # A unit arrow along +z: shaft from 0 to 1 (scaled to length L), head placed at L.
            m.SetObject(self._path("actions", name, "shaft", "body"), Cylinder(0.004, 1.0), color)
            m.SetTransform(
                self._path("actions", name, "shaft", "body"), RigidTransform([0, 0, 0.5])
            )
            m.SetObject(self._path("actions", name, "head", "cone"), MeshcatCone(0.02, 0.01, 0.01),
                        color)  # fmt: skip
            # MeshcatCone's apex is at its origin, opening along +z: flip it to point forward.
            m.SetTransform(
                self._path("actions", name, "head", "cone"),
                RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.02]),
            )
        self._created = True

    def _create_object(self, label: str, time: float) -> None:
        m = self._meshcat
        for role in ROLES:
            m.SetObject(self._path("objects", label, "shape", role), Sphere(1.0), ROLE_COLORS[role])
        for name, color in _PLANE_COLORS.items():
            m.SetObject(
                self._path("planes", label, name),
                Box(self._plane_size, self._plane_size, 0.002),
                color,
            )
        if self._recording_start is not None and time > self._recording_start:
            # Objects cannot be animated into existence: hide them until now.
            for path in (self._path("objects", label), self._path("planes", label)):
                m.SetProperty(path, "visible", False, self._recording_start)
        self._drawn.add(label)

    def _set_ellipsoid(self, path: str, ellipsoid: Ellipsoid, time: float) -> None:
        X = RigidTransform(RotationMatrix(ellipsoid.rotation), ellipsoid.center)
        self._meshcat.SetTransform(path, X, time)
        self._meshcat.SetProperty(path + "/shape", "scale", list(ellipsoid.semi_axes), time)

    def _set_choice(self, path: str, names: Iterable[str], chosen: str | None, time: float):
        for name in names:
            self._meshcat.SetProperty(f"{path}/{name}", "visible", name == chosen, time)

    def _set_arrow(self, name: str, origin: np.ndarray, delta: np.ndarray, time: float) -> None:
        m, path = self._meshcat, self._path("actions", name)
        length = float(np.linalg.norm(delta)) * self._arrow_scale
        if length < 1e-4:
            m.SetProperty(path, "visible", False, time)
            return
        m.SetProperty(path, "visible", True, time)
        R = RotationMatrix.MakeFromOneVector(delta, 2)
        m.SetTransform(path, RigidTransform(R, origin), time)
        m.SetProperty(path + "/shaft", "scale", [1.0, 1.0, length], time)
        m.SetTransform(path + "/head", RigidTransform([0, 0, length]), time)

    # ------------------------------------------------------------------ one tick

    def Draw(self, view: FilterView) -> None:
        """Draws one tick at `view.time` (also into the recording, if Meshcat records)."""
        time = view.time
        if not self._created:
            self._create_static()
        if self._recording_start is None:
            self._recording_start = time
        X_WE, status, obstacles = view.X_WE, view.filter_status, view.obstacles
        estimate = view.target_estimate
        robot = None  # the end-effector ellipsoid (the arrows' origin)
        chosen = "stopped" if status.emergency_stop else "free"
        if X_WE is not None:
            robot = self._qp_shape.end_effector_ellipsoid(
                X_WE.translation(), X_WE.rotation().matrix(), view.ee_shape
            )
        # The robot body the filter protects: its parts when it has several, else R.
        parts = {part.name: part.ellipsoid for part in getattr(view.robot_body, "parts", ())}
        shown = parts or ({} if robot is None else {"end_effector": robot})
        for name, ellipsoid in shown.items():
            path = self._path("body", name)
            if name not in self._body_parts:
                for color_name, color in _EE_COLORS.items():
                    self._meshcat.SetObject(f"{path}/shape/{color_name}", Sphere(1.0), color)
                self._body_parts.add(name)
            self._meshcat.SetProperty(path, "visible", True, time)
            self._set_ellipsoid(path, ellipsoid, time)
            self._set_choice(f"{path}/shape", _EE_COLORS, chosen, time)
        for name in self._body_parts - set(shown):
            self._meshcat.SetProperty(self._path("body", name), "visible", False, time)

        ellipsoids = view.ellipsoids()
        named_target = estimate.target if estimate is not None else self._task_objects[0]
        roles = object_roles(
            ellipsoids, (o.name for o in obstacles), named_target, self._task_objects[1]
        )
        for label, ellipsoid in ellipsoids.items():
            if label not in self._drawn:
                self._create_object(label, time)
            self._meshcat.SetProperty(self._path("objects", label), "visible", True, time)
            self._set_ellipsoid(self._path("objects", label), ellipsoid, time)
            self._set_choice(self._path("objects", label, "shape"), ROLES, roles[label], time)
        for label in self._drawn - set(ellipsoids):  # lost tracks
            self._meshcat.SetProperty(self._path("objects", label), "visible", False, time)

        barriers = dict(zip(status.obstacle_names, status.barrier_values, strict=False))
        for label in self._drawn:
            h = barriers.get(label, np.inf)
            path = self._path("planes", label)
            # The filter's plane against the part nearest the obstacle (R for one ellipsoid).
            plane = status.plane(label) if h < self._plane_range else None
            if plane is None:
                self._meshcat.SetProperty(path, "visible", False, time)
                continue
            n, p = plane
            self._meshcat.SetProperty(path, "visible", True, time)
            self._meshcat.SetTransform(
                path, RigidTransform(RotationMatrix.MakeFromOneVector(n, 2), p), time
            )
            chosen = "active" if label in status.active_obstacles else "inactive"
            self._set_choice(path, _PLANE_COLORS, chosen, time)

        poses = view.object_poses or {}
        for label in self._scene_labels:
            if label in poses:
                self._meshcat.SetTransform(self._path("scene", label), poses[label], time)

        origin = robot.center if robot is not None else np.zeros(3)
        for name, action in (("nominal", view.nominal_action), ("filtered", view.safe_action)):
            step = np.zeros(3) if action is None else np.asarray(action)[:3]
            delta = step * self._max_translation  # the commanded per-step motion, metres
            self._set_arrow(name, origin, delta, time)
