"""EllipsoidTracker: per-object ellipsoids from the scene's cameras, as a Drake LeafSystem."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import AbstractParameterIndex, LeafSystem, ValueProducer

from knows_drake.perception import (
    CameraFrame,
    ObjectEllipsoidTracker,
    PerceptionNoise,
    Segmenter,
    TrackerConfig,
    TrackerState,
    obstacles_from_tracks,
)
from knows_drake.perception.end_effector import carried_extent
from knows_drake.systems.libero_scene import camera_port_prefix

# The state before the first tick (Drake's abstract values cannot hold None).
_NOT_STARTED = TrackerState(float("nan"), ())


class EllipsoidTracker(LeafSystem):
    """Segments, fits (t = 0) and tracks (every tick) the movable objects' ellipsoids.

    Input ports, for each camera with port prefix P (agentview, wrist, ...): P_depth, and the
    images the segmenter needs (P_segmentation for the simulator's, P_rgb for a learned one);
    P_rgb too when `use_color` (colour re-associates tracks after identity swaps); cameras
    (mapping camera name -> CameraInfo), which a segmenter with `uses_camera_info` (the learned
    one: it names same-looking objects by where they are) also gets.
    Output port: tracked_objects (tuple of knows_drake.perception.TrackedObject).

    Timing as in knows_drake.systems: tracked_objects at t_k comes from the images at t_k and the
    tracks of t_{k-1}.
    State: the tracker's immutable TrackerState (None until the first tick: the t = 0 fit).
    Parameter: the objects the episode parks out of the workspace (SetAbsentObjects), handed
    to a segmenter with `uses_absent_objects` (the learned one masks none of them).
    `noise` corrupts what the tracker reads, reproducibly: step k uses the generator seeded by
    (noise_seed, k).
    """

    def __init__(
        self,
        segmenter: Segmenter,
        cameras: Sequence[str],
        *,
        config: TrackerConfig | None = None,
        noise: PerceptionNoise | None = None,
        noise_seed: int = 0,
        use_color: bool = True,
        control_period: float = 0.05,
    ):
        super().__init__()
        if not cameras:
            raise ValueError("EllipsoidTracker needs at least one camera")
        self._tracker = ObjectEllipsoidTracker(config)
        self._segmenter = segmenter
        self._camera_info = bool(getattr(segmenter, "uses_camera_info", False))
        self._hands_absent = bool(getattr(segmenter, "uses_absent_objects", False))
        self._noise = noise or PerceptionNoise()
        self._noise_seed = int(noise_seed)
        self._period = float(control_period)
        wanted = set(segmenter.inputs) | {"depth"} | ({"rgb"} if use_color else set())
        unknown = wanted - {"rgb", "depth", "segmentation"}
        if unknown:
            raise ValueError(f"segmenter asks for unknown images {sorted(unknown)}")
        self._ports = {}  # camera -> {image kind: input port}
        for camera in cameras:
            prefix = camera_port_prefix(camera)
            self._ports[camera] = {
                kind: self.DeclareAbstractInputPort(
                    f"{prefix}_{kind}", AbstractValue.Make(np.zeros((1, 1)))
                )
                for kind in sorted(wanted)
            }
        self._cameras = self.DeclareAbstractInputPort("cameras", AbstractValue.Make({}))
        self._state = self.DeclareAbstractState(AbstractValue.Make(_NOT_STARTED))
        # The objects this episode keeps out of the workspace (SetAbsentObjects), for a segmenter
        # with `uses_absent_objects`: a parameter, so that a context carries its episode's.
        self._absent = self.DeclareAbstractParameter(AbstractValue.Make(frozenset()))
        self._output = self.DeclareAbstractOutputPort(
            "tracked_objects",
            lambda: AbstractValue.Make(()),
            lambda context, output: output.set_value(self._EvalState(context).tracks),
            prerequisites_of_calc={self.all_sources_ticket()},
        )
        self._state_cache = self.DeclareCacheEntry(
            "tracker_state",
            ValueProducer(allocate=AbstractValue.Make(_NOT_STARTED).Clone, calc=self._CalcState),
            prerequisites_of_calc={self.all_sources_ticket()},
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._Update)

    def _EvalState(self, context) -> TrackerState:
        return self._state_cache.Eval(context)

    def _CalcState(self, context, output):
        previous = context.get_abstract_state(self._state).get_value()
        if previous is _NOT_STARTED or np.isnan(previous.time):
            previous = None
        time = context.get_time()
        if previous is not None and previous.time == time:
            output.set_value(previous)
            return
        infos = self._cameras.Eval(context)
        frames, masks = [], {}
        for camera, ports in self._ports.items():
            if camera not in infos:
                raise ValueError(
                    f"no CameraInfo for {camera!r}; the cameras port has {list(infos)}"
                )
            images = {kind: port.Eval(context) for kind, port in ports.items()}
            frame = CameraFrame.from_camera_info(infos[camera], images["depth"], images.get("rgb"))
            frames.append(frame)
            extra = {"camera_info": infos[camera]} if self._camera_info else {}
            if self._hands_absent:
                extra["absent"] = context.get_abstract_parameter(self._absent).get_value()
            masks[camera] = self._segmenter.segment(camera, **images, **extra)
        step = int(round(time / self._period))
        frames, masks = self._noise.apply(
            frames, masks, time, np.random.default_rng([self._noise_seed, step])
        )
        output.set_value(self._tracker.step(previous, frames, masks, time))

    def _Update(self, context, state):
        state.get_mutable_abstract_state(int(self._state)).set_value(self._EvalState(context))

    @property
    def config(self) -> TrackerConfig:
        """The tracker's parameters (result rows record its `hidden_side`)."""
        return self._tracker.config

    @property
    def segmenter_name(self) -> str:
        """What result rows record: the segmenter's `name` (e.g. "simulator")."""
        return str(getattr(self._segmenter, "name", type(self._segmenter).__name__))

    def SetAbsentObjects(self, context, names) -> None:
        """Names the objects this episode keeps out of the workspace (e.g.
        EpisodeScenario.parked_objects); a segmenter with `uses_absent_objects` gives them no
        mask. Others ignore it."""
        context.get_mutable_abstract_parameter(self._absent).set_value(frozenset(map(str, names)))

    def GetTrackerState(self, context) -> TrackerState | None:
        """The stored tracks (None before the first tick)."""
        state = context.get_abstract_state(self._state).get_value()
        return None if np.isnan(state.time) else state


class TrackedObstacles(LeafSystem):
    """Tracks -> the CbfQpFilter's obstacles: every fitted track except the excluded labels
    (the privileged targets for `tracked_oracle`; the estimated target for KNOWS).

    Input ports: tracked_objects; with `excluded_input` also excluded_labels (a tuple of
    labels, e.g. the TargetEstimator's target: () when it abstains); with `exclude_held` also
    X_WE and gripper, to leave out the object the gripper holds (it moves with the gripper, so
    as an obstacle it would stop every motion).
    Output port: obstacles (tuple of knows_drake.cbf.Obstacle).
    Labels excluded for the whole episode are a parameter of the Context (`SetExcluded`); those
    of the input port and the held object are added to them.
    """

    def __init__(
        self,
        exclude: Sequence[str] = (),
        *,
        excluded_input: bool = False,
        exclude_held: bool = False,
    ):
        super().__init__()
        self._tracks = self.DeclareAbstractInputPort("tracked_objects", AbstractValue.Make(()))
        self._excluded_labels = (
            self.DeclareAbstractInputPort("excluded_labels", AbstractValue.Make(()))
            if excluded_input
            else None
        )
        self._X_WE = self._gripper = None
        if exclude_held:
            self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
            self._gripper = self.DeclareVectorInputPort("gripper", 2)
        self._exclude = self.DeclareAbstractParameter(AbstractValue.Make(tuple(exclude)))
        prerequisites = {
            self._tracks.ticket(),
            self.abstract_parameter_ticket(AbstractParameterIndex(self._exclude)),
        }
        for port in (self._excluded_labels, self._X_WE, self._gripper):
            if port is not None:
                prerequisites.add(port.ticket())
        self.DeclareAbstractOutputPort(
            "obstacles",
            lambda: AbstractValue.Make(()),
            self._CalcObstacles,
            prerequisites_of_calc=prerequisites,
        )

    def _CalcObstacles(self, context, output):
        excluded = tuple(context.get_abstract_parameter(self._exclude).get_value())
        if self._excluded_labels is not None:
            excluded += tuple(self._excluded_labels.Eval(context))
        tracks = self._tracks.Eval(context)
        if self._X_WE is not None:
            X_WE, fingers = self._X_WE.Eval(context), self._gripper.Eval(context)
            excluded += tuple(
                track.label
                for track in tracks
                if carried_extent(X_WE.rotation().matrix(), X_WE.translation(), fingers,
                                  track.ellipsoid) is not None
            )  # fmt: skip
        output.set_value(obstacles_from_tracks(tracks, excluded))

    def SetExcluded(self, context, labels: Sequence[str]) -> None:
        context.get_mutable_abstract_parameter(self._exclude).set_value(tuple(labels))
