"""EpisodeMeshcatVisualizer: the safety filter's world drawn in Meshcat at every control tick, a
publisher in the SafeLIBERO diagram (the drawing itself: knows_drake.visualization's
MeshcatFilterDrawing)."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from knows_drake.attention.target import TargetEstimate
from knows_drake.cbf import ACTION_SIZE, CbfQpConfig, FilterStatus
from knows_drake.values import CONTROL_PERIOD, RobotBody
from knows_drake.visualization.meshcat_drawing import MeshcatFilterDrawing, separating_point
from knows_drake.visualization.probe import FilterView, filter_config_of, find_sources

__all__ = ["AddMeshcatVisualizer", "EpisodeMeshcatVisualizer", "separating_point"]


class EpisodeMeshcatVisualizer(LeafSystem):
    """Draws one SafeLIBERO tick in Meshcat: a publisher at the control period (and on
    ForcedPublish).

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
            which move the context point clouds of `drawing.SetSceneGeometry`.
        robot_body: the robot body the filter protects (knows_drake.values.RobotBody), drawn
            part by part; unconnected, the end-effector ellipsoid alone.

    Timing: the publish at t_k reads what the filter reads at t_k (before the updates at t_k),
    so it costs no extra evaluation: Drake's caches serve both. `kwargs` go to
    MeshcatFilterDrawing (colours by role, hyperplanes, arrows: see there).
    """

    def __init__(
        self,
        meshcat: Meshcat,
        *,
        filter_config: CbfQpConfig | None = None,
        period: float = CONTROL_PERIOD,
        **kwargs,
    ):
        super().__init__()
        self._drawing = MeshcatFilterDrawing(meshcat, filter_config=filter_config, **kwargs)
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
        self._robot_body = self.DeclareAbstractInputPort(
            "robot_body", AbstractValue.Make(RobotBody())
        )
        self.DeclarePeriodicPublishEvent(period, 0.0, self._Publish)
        self.DeclareForcedPublishEvent(self._Publish)

    @property
    def drawing(self) -> MeshcatFilterDrawing:
        """What it draws with: Reset, SetTaskObjects, SetSceneGeometry (display settings)."""
        return self._drawing

    @property
    def prefix(self) -> str:
        return self._drawing.prefix

    def _value(self, port, context):
        return port.Eval(context) if port.HasValue(context) else None

    def _Publish(self, context) -> None:
        self._drawing.Draw(
            FilterView(
                time=context.get_time(),
                X_WE=self._value(self._X_WE, context),
                ee_shape=self._value(self._ee_shape, context),
                nominal_action=self._value(self._nominal, context),
                safe_action=self._value(self._safe, context),
                filter_status=self._value(self._status, context) or FilterStatus(),
                obstacles=tuple(self._value(self._obstacles, context) or ()),
                tracked_objects=tuple(self._value(self._tracks, context) or ()),
                target_estimate=self._value(self._estimate, context),
                attention=None,
                object_poses=self._value(self._object_poses, context),
                robot_body=self._value(self._robot_body, context),
            )
        )


def AddMeshcatVisualizer(
    builder: DiagramBuilder, meshcat: Meshcat, *, name: str = "meshcat_visualizer", **kwargs
) -> EpisodeMeshcatVisualizer:
    """Adds an EpisodeMeshcatVisualizer to a builder holding SafeLIBERO's subsystems ("scene",
    "policy", "cbf_qp_filter", "ellipsoid_tracker", "target_estimator", "tracked_obstacles" or
    "obstacles", "end_effector_shape", "robot_body": whichever the method has) and connects it
    to them.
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
