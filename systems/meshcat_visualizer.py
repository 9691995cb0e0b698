"""EpisodeMeshcatVisualizer: what the safety filter sees and does, drawn in Meshcat each tick.

The LIBERO physics lives in MuJoCo, so Meshcat shows the filter's own world: the end-effector
ellipsoid R, every tracked (or snapshot) object ellipsoid coloured by its role this tick, the
separating hyperplane of each barrier near its limit, and the nominal and filtered translation
actions as arrows from the end effector.

Meshcat tree (all under `prefix`, default "/knows"):
    end_effector/shape/{free,stopped}        R; "stopped" while the filter is in emergency stop
    objects/<label>/shape/{target,destination,obstacle,spared}
    planes/<label>/{active,inactive}          a thin square patch on the hyperplane
    actions/{nominal,filtered}/{shaft,head}
    scene/table, scene/<object>               context: the table top, each object's ground-truth
                                              points (SetSceneGeometry) moved by object_poses
Shapes are unit spheres scaled by a "scale" property and roles are children toggled by
"visible", so a recording (Meshcat.StartRecording) animates all of it: Meshcat animations carry
transforms and properties but not new objects.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatCone, Rgba, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.perception import PointCloud
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from knows_drake.attention.target import TargetEstimate
from knows_drake.cbf import ACTION_SIZE, CbfQp, CbfQpConfig, FilterStatus
from knows_drake.cbf.barrier import separating_normal
from knows_drake.geometry import Ellipsoid
from knows_drake.values import CONTROL_PERIOD
from knows_drake.visualization.probe import find_sources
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


class EpisodeMeshcatVisualizer(LeafSystem):
    """Draws one SafeLIBERO tick in Meshcat: a publisher at the control period.

    Input ports (all read-only, each optional to connect; an unconnected one draws nothing):
        X_WE: the end-effector pose (RigidTransform), the scene's.
        ee_shape: this tick's end-effector ellipsoid [a_x, a_y, a_z, p_EC] in E (default: the
            filter configuration's).
        nominal_action, safe_action: the policy's and the filter's 7-D actions.
        filter_status: the CbfQpFilter's FilterStatus (barrier values, active rows, e-stop).
        obstacles: the filter's obstacles (tuple of knows_drake.cbf.Obstacle).
        tracked_objects: the EllipsoidTracker's tracks (tuple of TrackedObject).
        target_estimate: the TargetEstimator's TargetEstimate (KNOWS' named target).
        object_poses: the scene's ground-truth object poses (mapping name -> RigidTransform),
            which move the context point clouds of SetSceneGeometry.

    Roles, first match wins: obstacle (in the filter's obstacles), target (the estimator's
    target, else the task's target object), destination (the task's), spared (tracked, not an
    obstacle). The task's objects are display settings (`SetTaskObjects`), like the Meshcat
    itself; nothing here is written back into the diagram.

    Hyperplanes: for every obstacle whose barrier value is below `plane_range` metres, the best
    separating hyperplane between R and it (what the filter's virtual normal tracks), drawn
    "active" when its row is tight at the QP's solution.
    """

    def __init__(
        self,
        meshcat: Meshcat,
        *,
        filter_config: CbfQpConfig | None = None,
        prefix: str = "/knows",
        period: float = CONTROL_PERIOD,
        plane_range: float = 0.08,
        plane_size: float = 0.12,
        arrow_scale: float = 4.0,
    ):
        super().__init__()
        self._meshcat = meshcat
        self._qp_shape = CbfQp(filter_config or CbfQpConfig())  # only its end-effector shape
        self._max_translation = self._qp_shape.config.max_translation
        self._prefix = prefix.rstrip("/")
        self._plane_range = float(plane_range)
        self._plane_size = float(plane_size)
        self._arrow_scale = float(arrow_scale)  # arrow length / the action's per-step motion
        self._task_objects: tuple[str | None, str | None] = (None, None)
        self._drawn: set[str] = set()  # labels whose Meshcat objects exist
        self._recording_start = None  # first time published since Reset (new paths hide before)
        self._created = False  # the end effector and arrows exist
        self._scene_labels: tuple[str, ...] = ()  # objects drawn as context point clouds

        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._ee_shape = self.DeclareVectorInputPort("ee_shape", 6)
        self._nominal = self.DeclareVectorInputPort("nominal_action", ACTION_SIZE)
        self._safe = self.DeclareVectorInputPort("safe_action", ACTION_SIZE)
        self._status = self.DeclareAbstractInputPort(
            "filter_status", AbstractValue.Make(FilterStatus())
        )
        self._obstacles = self.DeclareAbstractInputPort("obstacles", AbstractValue.Make(()))
        self._tracks = self.DeclareAbstractInputPort("tracked_objects", AbstractValue.Make(()))
        self._estimate = self.DeclareAbstractInputPort(
            "target_estimate",
            AbstractValue.Make(TargetEstimate(target=None, reason="", obstacles=())),
        )
        self._object_poses = self.DeclareAbstractInputPort("object_poses", AbstractValue.Make({}))
        self.DeclarePeriodicPublishEvent(period, 0.0, self._Publish)
        self.DeclareForcedPublishEvent(self._Publish)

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
        for name, color in _EE_COLORS.items():
            m.SetObject(self._path("end_effector", "shape", name), Sphere(1.0), color)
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

    # ------------------------------------------------------------------ the publisher

    def _value(self, port, context):
        return port.Eval(context) if port.HasValue(context) else None

    def _Publish(self, context) -> None:
        time = context.get_time()
        if not self._created:
            self._create_static()
        if self._recording_start is None:
            self._recording_start = time
        X_WE = self._value(self._X_WE, context)
        status = self._value(self._status, context) or FilterStatus()
        obstacles = self._value(self._obstacles, context) or ()
        tracks = self._value(self._tracks, context) or ()
        estimate = self._value(self._estimate, context)

        robot = None
        if X_WE is not None:
            ee_shape = self._value(self._ee_shape, context)
            robot = self._qp_shape.end_effector_ellipsoid(
                X_WE.translation(), X_WE.rotation().matrix(), ee_shape
            )
            self._set_ellipsoid(self._path("end_effector"), robot, time)
            chosen = "stopped" if status.emergency_stop else "free"
            self._set_choice(self._path("end_effector", "shape"), _EE_COLORS, chosen, time)

        ellipsoids = {t.label: t.ellipsoid for t in tracks if t.ellipsoid is not None}
        ellipsoids.update((o.name, o.ellipsoid) for o in obstacles)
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
        by_name = {o.name: o for o in obstacles}
        for label in self._drawn:
            h = barriers.get(label, np.inf)
            path = self._path("planes", label)
            if robot is None or label not in by_name or not h < self._plane_range:
                self._meshcat.SetProperty(path, "visible", False, time)
                continue
            obstacle = by_name[label].ellipsoid
            n = separating_normal(robot, obstacle)
            p = separating_point(robot, obstacle, n)
            self._meshcat.SetProperty(path, "visible", True, time)
            self._meshcat.SetTransform(
                path, RigidTransform(RotationMatrix.MakeFromOneVector(n, 2), p), time
            )
            chosen = "active" if label in status.active_obstacles else "inactive"
            self._set_choice(path, _PLANE_COLORS, chosen, time)

        poses = self._value(self._object_poses, context) or {}
        for label in self._scene_labels:
            if label in poses:
                self._meshcat.SetTransform(self._path("scene", label), poses[label], time)

        origin = robot.center if robot is not None else np.zeros(3)
        for name, port in (("nominal", self._nominal), ("filtered", self._safe)):
            action = self._value(port, context)
            step = np.zeros(3) if action is None else np.asarray(action)[:3]
            delta = step * self._max_translation  # the commanded per-step motion, metres
            self._set_arrow(name, origin, delta, time)


def filter_config_of(system_lookup) -> CbfQpConfig | None:
    """The CbfQpFilter's configuration, if the diagram has a filter."""
    if system_lookup.HasSubsystemNamed("cbf_qp_filter"):
        return system_lookup.GetSubsystemByName("cbf_qp_filter").qp.config
    return None


def AddMeshcatVisualizer(
    builder: DiagramBuilder, meshcat: Meshcat, *, name: str = "meshcat_visualizer", **kwargs
) -> EpisodeMeshcatVisualizer:
    """Adds an EpisodeMeshcatVisualizer to a builder holding SafeLIBERO's subsystems ("scene",
    "policy", "cbf_qp_filter", "ellipsoid_tracker", "target_estimator", "tracked_obstacles" or
    "obstacles", "end_effector_shape": whichever the method has) and connects it to them.
    `kwargs` go to EpisodeMeshcatVisualizer (default filter_config: the filter's)."""
    kwargs.setdefault("filter_config", filter_config_of(builder))
    visualizer = builder.AddNamedSystem(name, EpisodeMeshcatVisualizer(meshcat, **kwargs))
    inputs = [visualizer.get_input_port(i).get_name() for i in range(visualizer.num_input_ports())]
    for port, (system_name, output) in find_sources(builder, inputs).items():
        builder.Connect(
            builder.GetSubsystemByName(system_name).GetOutputPort(output),
            visualizer.GetInputPort(port),
        )
    return visualizer
