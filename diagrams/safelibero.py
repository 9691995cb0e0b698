"""SafeLIBERO diagrams (policy -> [safety filter] -> LIBERO scene) and the episode loop.

Methods:
- `no_cbf`: the policy drives the scene directly.
- `naive`: one ground-truth ellipsoid of the active obstacle, fitted at t = 0 (after settling)
  and never updated, goes to a CbfQpFilter between the policy and the scene.
- `tracked_oracle`: the EllipsoidTracker's ellipsoids of every movable object seen (fitted from
  segmentation and depth at t = 0, moved with their centroids every tick), except the task's
  target and destination (privileged), go to the filter.
- `tracked_obstacle` (an ablation, built as `tracked_oracle`): the EllipsoidTracker's ellipsoid
  of the benchmark's obstacle alone, every other object spared. Between Naive (the obstacle's
  ground-truth ellipsoid at t = 0) and tracked_oracle (also every neighbour of the target), it
  separates what the tracked ellipsoid costs from what the extra obstacles cost.
- `knows`: the same tracked ellipsoids, except the object the policy's own attention names as
  its target (AttentionExtractor -> TargetEstimator; none while it abstains) and the object the
  gripper holds. Needs a VLA policy (VlaPolicy) whose chunks carry hooked layer inputs.

Wiring rule for policies: every input port of the policy system is connected to the scene
output port of the same name (e.g. X_WE, gripper, object_poses, agentview_rgb), and its output
port `action` is the nominal action.
"""

import time
from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem

from knows_drake.attention.target import TargetEstimatorConfig
from knows_drake.benchmark.ground_truth import (  # libero_filter_config: re-exported here
    ground_truth_obstacle,
    libero_filter_config,
)
from knows_drake.benchmark.metrics import CollisionMonitor, EpisodeResult, episode_result
from knows_drake.cbf import CbfQpConfig
from knows_drake.perception import PerceptionNoise, SimulatorSegmenter, TrackerConfig
from knows_drake.sim.libero_scene import CONTROL_PERIOD, LiberoScene
from knows_drake.systems.attention import AttentionExtractor, TargetEstimator
from knows_drake.systems.cbf_qp_filter import CbfQpFilter
from knows_drake.systems.ellipsoid_tracker import EllipsoidTracker, TrackedObstacles
from knows_drake.systems.end_effector_shape import EndEffectorShape
from knows_drake.systems.libero_scene import LiberoSceneSystem, camera_port_prefix
from knows_drake.systems.obstacle_sources import ObstacleSnapshot

METHODS = ("no_cbf", "naive", "tracked_oracle", "tracked_obstacle", "knows")
# What each tracked method's filter never treats as an obstacle (EpisodeRunner.run's `spare`);
# knows spares what its TargetEstimator names instead.
SPARED_BY_METHOD = {"tracked_oracle": "task_objects", "tracked_obstacle": "non_obstacles"}
SPARE_MODES = (None, "task_objects", "all", "non_obstacles")  # EpisodeRunner.run's `spare`


def _connect_policy(builder: DiagramBuilder, scene_system: LeafSystem, policy: LeafSystem):
    for i in range(policy.num_input_ports()):
        port = policy.get_input_port(i)
        if not scene_system.HasOutputPort(port.get_name()):
            offered = [
                scene_system.get_output_port(j).get_name()
                for j in range(scene_system.num_output_ports())
            ]
            raise ValueError(
                f"policy input port {port.get_name()!r} has no scene output of that name; "
                f"the scene offers {offered}"
            )
        builder.Connect(scene_system.GetOutputPort(port.get_name()), port)


def MakeNoCbfDiagram(scene: LiberoScene, policy: LeafSystem) -> Diagram:
    """policy -> scene."""
    builder = DiagramBuilder()
    scene_system = builder.AddNamedSystem("scene", LiberoSceneSystem(scene))
    builder.AddNamedSystem("policy", policy)
    _connect_policy(builder, scene_system, policy)
    builder.Connect(policy.GetOutputPort("action"), scene_system.GetInputPort("action"))
    return builder.Build()


def AddEllipsoidTracker(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    *,
    segmenter=None,
    config: TrackerConfig | None = None,
    noise: PerceptionNoise | None = None,
    noise_seed: int = 0,
) -> EllipsoidTracker:
    """Adds an EllipsoidTracker fed by every camera of the scene (default segmenter: the
    simulator's segmentation of the scene's movable objects)."""
    scene = scene_system.scene
    segmenter = segmenter or SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    tracker = builder.AddNamedSystem(
        "ellipsoid_tracker",
        EllipsoidTracker(
            segmenter,
            scene.camera_names,
            config=config,
            noise=noise,
            noise_seed=noise_seed,
            control_period=CONTROL_PERIOD,
        ),
    )
    for camera in scene.camera_names:
        for kind in ("rgb", "depth", "segmentation"):
            name = f"{camera_port_prefix(camera)}_{kind}"
            if tracker.HasInputPort(name):
                builder.Connect(scene_system.GetOutputPort(name), tracker.GetInputPort(name))
    builder.Connect(scene_system.GetOutputPort("cameras"), tracker.GetInputPort("cameras"))
    return tracker


def _add_filter(
    builder, scene_system, policy, obstacles_port, filter_config, solver, ee_shape_input=False
):
    cbf_filter = builder.AddNamedSystem(
        "cbf_qp_filter",
        CbfQpFilter(
            filter_config or libero_filter_config(),
            solver=solver,
            control_period=CONTROL_PERIOD,
            ee_shape_input=ee_shape_input,
        ),
    )
    builder.Connect(policy.GetOutputPort("action"), cbf_filter.GetInputPort("nominal_action"))
    builder.Connect(scene_system.GetOutputPort("X_WE"), cbf_filter.GetInputPort("X_WE"))
    builder.Connect(obstacles_port, cbf_filter.GetInputPort("obstacles"))
    builder.Connect(cbf_filter.GetOutputPort("safe_action"), scene_system.GetInputPort("action"))
    builder.ExportOutput(cbf_filter.GetOutputPort("status"), "filter_status")
    return cbf_filter


def MakeTrackedOracleDiagram(
    scene: LiberoScene,
    policy: LeafSystem,
    *,
    filter_config: CbfQpConfig | None = None,
    solver=None,
    tracker_config: TrackerConfig | None = None,
    noise: PerceptionNoise | None = None,
    carrying_shape: bool = False,
) -> Diagram:
    """policy -> CbfQpFilter (obstacles: tracked ellipsoids, privileged targets left out) ->
    scene; the tracker reads the scene's cameras. With `carrying_shape`, the filter's
    end-effector ellipsoid grows to cover the target while the gripper holds it
    (EndEffectorShape). Off by default: grown at the grasp, next to the neighbours, the larger
    ellipsoid can start inside an obstacle's and make the QP infeasible (measured: spatial/0
    level II episode 0, 37 emergency stops and a failed episode with it, success without)."""
    builder = DiagramBuilder()
    scene_system = builder.AddNamedSystem("scene", LiberoSceneSystem(scene))
    builder.AddNamedSystem("policy", policy)
    _connect_policy(builder, scene_system, policy)
    tracker = AddEllipsoidTracker(builder, scene_system, config=tracker_config, noise=noise)
    obstacles = builder.AddNamedSystem("tracked_obstacles", TrackedObstacles())
    builder.Connect(
        tracker.GetOutputPort("tracked_objects"), obstacles.GetInputPort("tracked_objects")
    )
    cbf_filter = _add_filter(
        builder,
        scene_system,
        policy,
        obstacles.GetOutputPort("obstacles"),
        filter_config,
        solver,
        ee_shape_input=carrying_shape,
    )
    if carrying_shape:
        shape = builder.AddNamedSystem("end_effector_shape", EndEffectorShape())
        builder.Connect(scene_system.GetOutputPort("X_WE"), shape.GetInputPort("X_WE"))
        builder.Connect(scene_system.GetOutputPort("gripper"), shape.GetInputPort("gripper"))
        builder.Connect(
            tracker.GetOutputPort("tracked_objects"), shape.GetInputPort("tracked_objects")
        )
        builder.Connect(shape.GetOutputPort("ee_shape"), cbf_filter.GetInputPort("ee_shape"))
    builder.ExportOutput(tracker.GetOutputPort("tracked_objects"), "tracked_objects")
    return builder.Build()


def MakeNaiveDiagram(
    scene: LiberoScene,
    policy: LeafSystem,
    *,
    filter_config: CbfQpConfig | None = None,
    solver=None,
) -> Diagram:
    """policy -> CbfQpFilter (obstacles: one snapshot ellipsoid) -> scene."""
    builder = DiagramBuilder()
    scene_system = builder.AddNamedSystem("scene", LiberoSceneSystem(scene))
    builder.AddNamedSystem("policy", policy)
    _connect_policy(builder, scene_system, policy)
    obstacles = builder.AddNamedSystem("obstacles", ObstacleSnapshot())
    _add_filter(
        builder, scene_system, policy, obstacles.GetOutputPort("obstacles"), filter_config, solver
    )
    return builder.Build()


def house_attention_reader(policy, *, layer: int | None = None, head: int | None = None):
    """`chunk -> grid` of the house VLA behind a VlaPolicy: the (layer, head) given, else the
    unit that head selection wrote into the checkpoint's config."""
    from knows_drake.attention.extraction import extract_grid

    model = policy.policy.model
    layer = model.config.attention_layer if layer is None else layer
    head = model.config.attention_head if head is None else head
    if layer is None or head is None:
        raise ValueError(
            "no attention unit: give layer and head, or run head selection on the checkpoint"
        )
    instruction = policy.instruction

    def read_grid(chunk):
        return extract_grid(model, chunk, instruction, layer, head, camera="agentview")

    return read_grid


def attention_reader(policy, *, layer: int | None = None, head: int | None = None):
    """`chunk -> grid` (the agent-view attention grid, upright image orientation) for the VLA
    behind a VlaPolicy, whichever backend it is:
    - the house VLA: the (layer, head) given, else the unit head selection wrote into its config;
    - pi0.5: the expert's (layer, head) given (both required: head selection has not been run
      on real pi0.5 weights here), recomputed from the hooked layer inputs;
    - a policy server: the grid the server sent with the chunk (it chose the unit)."""
    from knows_drake.policies.house_vla import HouseVlaPolicy
    from knows_drake.policies.pi05 import Pi05Policy
    from knows_drake.policies.server import RemotePolicy

    vla = policy.policy
    if isinstance(vla, HouseVlaPolicy):
        return house_attention_reader(policy, layer=layer, head=head)
    if isinstance(vla, Pi05Policy):
        from knows_drake.attention.extraction import pi05_grid

        if layer is None or head is None:
            raise ValueError(
                "pi0.5 needs an attention unit: give its expert layer and head "
                "(python -m knows_drake.run --attention-unit LAYER,HEAD)"
            )
        if layer not in vla.hooked_layers:
            raise ValueError(f"layer {layer} is not hooked; the policy hooks {vla.hooked_layers}")

        def read_pi05_grid(chunk):
            return vla.grid_to_upright(pi05_grid(vla.model, chunk, layer, head))

        return read_pi05_grid
    if isinstance(vla, RemotePolicy):
        from knows_drake.policies.server import read_remote_grid

        return read_remote_grid
    raise TypeError(f"no attention reader for a {type(vla).__name__}")


def MakeKnowsDiagram(
    scene: LiberoScene,
    policy: LeafSystem,
    *,
    read_grid=None,
    estimator_config: TargetEstimatorConfig | None = None,
    filter_config: CbfQpConfig | None = None,
    solver=None,
    tracker_config: TrackerConfig | None = None,
    noise: PerceptionNoise | None = None,
) -> Diagram:
    """policy -> AttentionExtractor -> TargetEstimator; tracker -> TrackedObstacles (all tracked
    objects but the attended target and the held object) -> CbfQpFilter -> scene.

    `policy` is a VlaPolicy; `read_grid` (default: attention_reader(policy)) turns its chunks
    into the agent-view attention grid. Whether the filter extrapolates each obstacle
    with its tracked velocity is `filter_config.use_obstacle_velocity` (on by default)."""
    read_grid = read_grid or attention_reader(policy)
    builder = DiagramBuilder()
    scene_system = builder.AddNamedSystem("scene", LiberoSceneSystem(scene))
    builder.AddNamedSystem("policy", policy)
    _connect_policy(builder, scene_system, policy)
    tracker = AddEllipsoidTracker(builder, scene_system, config=tracker_config, noise=noise)
    extractor = builder.AddNamedSystem("attention_extractor", AttentionExtractor(read_grid))
    builder.Connect(policy.GetOutputPort("policy_step"), extractor.GetInputPort("policy_step"))
    estimator = builder.AddNamedSystem("target_estimator", TargetEstimator(estimator_config))
    builder.Connect(extractor.GetOutputPort("attention"), estimator.GetInputPort("attention"))
    builder.Connect(
        tracker.GetOutputPort("tracked_objects"), estimator.GetInputPort("tracked_objects")
    )
    builder.Connect(scene_system.GetOutputPort("cameras"), estimator.GetInputPort("cameras"))
    obstacles = builder.AddNamedSystem(
        "tracked_obstacles", TrackedObstacles(excluded_input=True, exclude_held=True)
    )
    builder.Connect(
        tracker.GetOutputPort("tracked_objects"), obstacles.GetInputPort("tracked_objects")
    )
    builder.Connect(
        estimator.GetOutputPort("target_labels"), obstacles.GetInputPort("excluded_labels")
    )
    for name in ("X_WE", "gripper"):
        builder.Connect(scene_system.GetOutputPort(name), obstacles.GetInputPort(name))
    _add_filter(
        builder, scene_system, policy, obstacles.GetOutputPort("obstacles"), filter_config, solver
    )
    builder.ExportOutput(tracker.GetOutputPort("tracked_objects"), "tracked_objects")
    builder.ExportOutput(estimator.GetOutputPort("target_estimate"), "target_estimate")
    builder.ExportOutput(extractor.GetOutputPort("attention"), "attention")
    return builder.Build()


def MakeSafeLiberoDiagram(method: str, scene: LiberoScene, policy: LeafSystem, **kwargs) -> Diagram:
    if method == "no_cbf":
        return MakeNoCbfDiagram(scene, policy)
    if method == "naive":
        return MakeNaiveDiagram(scene, policy, **kwargs)
    if method in ("tracked_oracle", "tracked_obstacle"):  # the runner spares what differs
        return MakeTrackedOracleDiagram(scene, policy, **kwargs)
    if method == "knows":
        return MakeKnowsDiagram(scene, policy, **kwargs)
    raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def privileged_targets(scenario) -> tuple[str, ...]:
    """The objects the task moves or places onto: never obstacles for the oracle methods."""
    return tuple(name for name in (scenario.target_object, scenario.destination) if name)


@dataclass
class EpisodeRunner:
    """Runs episodes of one task and level with one method: the scene and the diagram are built
    once and reused (building a LIBERO scene takes seconds)."""

    method: str
    diagram: Diagram
    scene: LiberoScene
    policy_name: str
    policy_weights: str | None = None  # recorded with each result (loading.policy_weights)

    def __post_init__(self):
        self.simulator = Simulator(self.diagram)
        self.scene_system = self.diagram.GetSubsystemByName("scene")
        self._has_filter = self.diagram.HasSubsystemNamed("cbf_qp_filter")
        # The oracle's privilege (target and destination are never obstacles) follows from its
        # diagram, tracked obstacles without a target estimator, not from its label: ablations
        # such as tracked_oracle_static keep it.
        tracked = self.diagram.HasSubsystemNamed("tracked_obstacles")
        self._privileged = tracked and not self.diagram.HasSubsystemNamed("target_estimator")
        # Recorded with each result: how often a VLA re-plans changes what it does.
        policy = (
            self.diagram.GetSubsystemByName("policy")
            if self.diagram.HasSubsystemNamed("policy")
            else None
        )
        self._actions_per_chunk = getattr(policy, "actions_per_chunk", None)
        self._initial_normal = (
            self.diagram.GetSubsystemByName("cbf_qp_filter").qp.config.initial_normal
            if self._has_filter
            else None
        )

    def run(self, scenario, *, on_step=None, spare: str | None = None) -> EpisodeResult:
        """One episode of `scenario` (a knows_drake.benchmark.scenarios.EpisodeScenario).

        `on_step(step, scene, context)`, if given, is called after every control step (e.g. for
        video, or to read a subsystem through `context`). `spare` is for benchmarks that study
        KNOWS' estimator on episodes it does not steer: "task_objects" makes a tracked method
        spare the privileged target and destination as `tracked_oracle` always does, "all"
        spares every object (the filter then passes the policy's actions through), and
        "non_obstacles" every object but the benchmark's obstacle (as `tracked_obstacle` does).
        Any exception inside the episode ends it as errored, with the reason; the caller's sweep
        goes on.
        """
        from knows_drake.benchmark.scenarios import reset_scene

        if spare not in SPARE_MODES:
            raise ValueError(f"spare must be one of {SPARE_MODES}, got {spare!r}")
        if spare and not self.diagram.HasSubsystemNamed("tracked_obstacles"):
            raise ValueError(f"spare={spare!r} needs a tracked method, not {self.method!r}")
        start = time.perf_counter()
        fields = dict(
            key=scenario.key,
            method=self.method,
            policy=self.policy_name,
            suite=scenario.suite,
            task_index=scenario.task_index,
            level=scenario.level,
            episode=scenario.episode,
            actions_per_chunk=self._actions_per_chunk,
            initial_normal=self._initial_normal,
            policy_weights=self.policy_weights,
        )
        monitor = CollisionMonitor((), scenario.active_obstacle, np.zeros(3))
        steps, success, stops, solve_ms, added_rotation, held = 0, False, 0, [], [], 0
        try:
            context = self.simulator.get_mutable_context()
            self.diagram.SetDefaultContext(context)
            reset_scene(self.scene, scenario)
            self.scene_system.AdoptScene(context)
            if self.diagram.HasSubsystemNamed("policy"):
                policy = self.diagram.GetSubsystemByName("policy")
                if hasattr(policy, "ResetEpisode"):  # e.g. a VLA's noise seed, hooks
                    policy.ResetEpisode(context)
            obstacle_names = tuple(
                name for name in (scenario.active_obstacle, scenario.pedestal) if name
            )
            monitor = CollisionMonitor(
                obstacle_names,
                scenario.active_obstacle,
                self.scene.object_pose(scenario.active_obstacle).translation.copy(),
            )
            if self._privileged and spare is None:  # never for KNOWS itself
                # *_static ablations spare what their method does
                spare = SPARED_BY_METHOD.get(self.method.removesuffix("_static"), "task_objects")
            if spare:
                spared = {
                    "all": self.scene.movable_object_names,
                    "task_objects": privileged_targets(scenario),
                    "non_obstacles": tuple(
                        name
                        for name in self.scene.movable_object_names
                        if name not in obstacle_names
                    ),
                }[spare]
                targets = self.diagram.GetSubsystemByName("tracked_obstacles")
                targets.SetExcluded(targets.GetMyMutableContextFromRoot(context), spared)
            if self.diagram.HasSubsystemNamed("end_effector_shape"):
                shape = self.diagram.GetSubsystemByName("end_effector_shape")
                shape.SetCandidates(
                    shape.GetMyMutableContextFromRoot(context), (scenario.target_object,)
                )
            if self.diagram.HasSubsystemNamed("obstacles"):
                snapshot = self.diagram.GetSubsystemByName("obstacles")
                snapshot.SetObstacles(
                    snapshot.GetMyMutableContextFromRoot(context),
                    (ground_truth_obstacle(self.scene, scenario.active_obstacle),),
                )
            if self._has_filter:
                status_port = self.diagram.GetOutputPort("filter_status")
            self.simulator.Initialize()
            for step in range(1, scenario.max_steps + 1):
                if self._has_filter:  # the filter's verdict on the action taken at this tick
                    status = status_port.Eval(context)
                    stops += status.emergency_stop
                    solve_ms.append(status.solve_time_s * 1e3)
                    added_rotation.append(getattr(status, "added_rotation", float("nan")))
                    held += getattr(status, "certificate", "") == "held_rotation"
                self.simulator.AdvanceTo(step * CONTROL_PERIOD)
                scene = self.scene_system.SyncScene(context)  # the env after `step` steps
                steps = step
                contacts = scene.contacts()
                monitor.update(
                    step,
                    scene.object_pose(scenario.active_obstacle).translation,
                    [contact.object_name for contact in contacts],
                    [contact.robot_geom for contact in contacts],
                )
                if on_step is not None:
                    on_step(step, scene, context)
                if scene.success():
                    success = True
                    break
            error = ""
        except Exception as exception:  # noqa: BLE001 - an episode must not end the sweep
            error = f"{type(exception).__name__}: {exception}"
        return episode_result(
            **fields,
            success=success,
            monitor=monitor,
            steps=steps,
            emergency_stops=stops,
            filter_ms_median=float(np.median(solve_ms)) if solve_ms else float("nan"),
            filter_added_rotation_mean=float(np.mean(added_rotation))
            if added_rotation
            else float("nan"),
            filter_added_rotation_max=float(np.max(added_rotation))
            if added_rotation
            else float("nan"),
            filter_held_rotation_steps=held if self._has_filter else None,
            wall_s=time.perf_counter() - start,
            error=error,
        )
