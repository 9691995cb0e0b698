"""SafeLIBERO diagrams: policy -> [safety filter] -> LIBERO scene, one builder for every method.

`MakeSafeLiberoDiagram(method, scene, policy)` reads the method's spec
(knows_drake.benchmark.methods) and wires it from the `Add*` helpers below:
- `no_cbf`: the policy drives the scene directly.
- `naive`: one ground-truth ellipsoid of the active obstacle, fitted at t = 0 (after settling)
  and never updated (an ObstacleSnapshot the episode sets), goes to a CbfQpFilter.
- tracked methods (`tracked_oracle`, `tracked_obstacle`, their `_static` ablations): the
  EllipsoidTracker's ellipsoids of every movable object seen (fitted from segmentation and
  depth at t = 0, moved with their centroids every tick), minus what the method spares (set per
  episode through TrackedObstacles.SetExcluded), go to the filter.
- `knows`: the same tracked ellipsoids, except the object the policy's own attention names as
  its target (AttentionExtractor -> TargetEstimator; none while it abstains) and the object the
  gripper holds. Needs a VLA policy (VlaPolicy) whose chunks carry hooked layer inputs.

With `passive_attention`, a method that does not read attention (`no_cbf`, `naive`, the tracked
oracles) also carries the tracker and AttentionExtractor -> TargetEstimator, whose outputs are
only exported (`tracked_objects`, `target_estimate`, `attention`): the policy's attention is
recorded while control stays the method's own.

Wiring rule for policies: every input port of the policy system is connected to the scene
output port of the same name (e.g. X_WE, gripper, object_poses, agentview_rgb), and its output
port `action` is the nominal action.
"""

from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem

from knows_drake.attention.target import TargetEstimatorConfig
from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.benchmark.methods import MethodSpec, method_spec
from knows_drake.cbf import CbfQpConfig
from knows_drake.perception import PerceptionNoise, Segmenter, SimulatorSegmenter, TrackerConfig
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.systems.attention import AttentionExtractor, TargetEstimator
from knows_drake.systems.cbf_qp_filter import CbfQpFilter
from knows_drake.systems.ellipsoid_tracker import EllipsoidTracker, TrackedObstacles
from knows_drake.systems.end_effector_shape import EndEffectorShape
from knows_drake.systems.libero_scene import LiberoSceneSystem, camera_port_prefix
from knows_drake.systems.obstacle_sources import ObstacleSnapshot
from knows_drake.systems.robot_body import RobotBodySource
from knows_drake.values import CONTROL_PERIOD


def attention_reader(policy, *, layer: int | None = None, head: int | None = None):
    """`chunk -> grid` (the agent-view attention grid, upright image orientation) of the VLA
    behind VlaPolicy `policy`, read by its own backend (house VLA, pi0.5 or a policy server):
    the (layer, head) given, else the backend's default unit."""
    read = policy.policy.attention_reader(layer=layer, head=head)
    instruction = policy.instruction

    def read_grid(chunk):
        return read(chunk, instruction)

    return read_grid


def AddLiberoScene(builder: DiagramBuilder, scene: LiberoScene) -> LiberoSceneSystem:
    """Adds the scene's co-simulation block, named "scene"."""
    return builder.AddNamedSystem("scene", LiberoSceneSystem(scene))


def AddPolicy(builder: DiagramBuilder, scene_system: LiberoSceneSystem, policy: LeafSystem):
    """Adds `policy`, named "policy", with every input port fed by the scene output of its name."""
    builder.AddNamedSystem("policy", policy)
    _connect_policy(builder, scene_system, policy)
    return policy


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


def MakeSegmenter(scene: LiberoScene, segmenter: str | Segmenter = "simulator") -> Segmenter:
    """The scene's segmenter: "simulator" (its instance segmentation of the movable objects),
    "learned" (knows_drake.perception.learned, the shipped weights), or a Segmenter as given."""
    if not isinstance(segmenter, str):
        return segmenter
    if segmenter == "simulator":
        return SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    if segmenter == "learned":
        from knows_drake.perception.learned import LearnedSegmenter  # lazy: imports torch

        return LearnedSegmenter.for_scene(scene)
    raise ValueError(f"unknown segmenter {segmenter!r}; choose simulator or learned")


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
    segmenter = MakeSegmenter(scene, segmenter or "simulator")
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


def AddObstacleSnapshot(builder: DiagramBuilder) -> ObstacleSnapshot:
    """Adds the Naive baseline's obstacle source, named "obstacles" (set per episode)."""
    return builder.AddNamedSystem("obstacles", ObstacleSnapshot())


def AddAttentionTarget(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    policy: LeafSystem,
    tracker: EllipsoidTracker,
    *,
    read_grid,
    estimator_config: TargetEstimatorConfig | None = None,
) -> tuple[AttentionExtractor, TargetEstimator]:
    """Adds policy -> AttentionExtractor -> TargetEstimator (with the tracked objects and the
    cameras): the target the policy's attention names, on `target_labels`."""
    extractor = builder.AddNamedSystem("attention_extractor", AttentionExtractor(read_grid))
    builder.Connect(policy.GetOutputPort("policy_step"), extractor.GetInputPort("policy_step"))
    estimator = builder.AddNamedSystem("target_estimator", TargetEstimator(estimator_config))
    builder.Connect(extractor.GetOutputPort("attention"), estimator.GetInputPort("attention"))
    builder.Connect(
        tracker.GetOutputPort("tracked_objects"), estimator.GetInputPort("tracked_objects")
    )
    builder.Connect(scene_system.GetOutputPort("cameras"), estimator.GetInputPort("cameras"))
    return extractor, estimator


def AddTrackedObstacles(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    tracker: EllipsoidTracker,
    *,
    target_estimator: TargetEstimator | None = None,
) -> TrackedObstacles:
    """Adds the tracked objects -> obstacles stage, named "tracked_obstacles". With a
    `target_estimator`, the estimated target and the held object are left out each tick;
    without, what the episode sets through SetExcluded."""
    if target_estimator is None:
        obstacles = builder.AddNamedSystem("tracked_obstacles", TrackedObstacles())
    else:
        obstacles = builder.AddNamedSystem(
            "tracked_obstacles", TrackedObstacles(excluded_input=True, exclude_held=True)
        )
    builder.Connect(
        tracker.GetOutputPort("tracked_objects"), obstacles.GetInputPort("tracked_objects")
    )
    if target_estimator is not None:
        builder.Connect(
            target_estimator.GetOutputPort("target_labels"),
            obstacles.GetInputPort("excluded_labels"),
        )
        for name in ("X_WE", "gripper"):
            builder.Connect(scene_system.GetOutputPort(name), obstacles.GetInputPort(name))
    return obstacles


def AddCbfQpFilter(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    policy: LeafSystem,
    obstacles_port,
    *,
    filter_config: CbfQpConfig,
    solver=None,
    ee_shape_input: bool = False,
) -> CbfQpFilter:
    """Adds policy action -> CbfQpFilter -> scene action, named "cbf_qp_filter", its status
    exported as `filter_status`."""
    cbf_filter = builder.AddNamedSystem(
        "cbf_qp_filter",
        CbfQpFilter(
            filter_config,
            solver=solver,
            control_period=CONTROL_PERIOD,
            ee_shape_input=ee_shape_input,
        ),
    )
    builder.Connect(policy.GetOutputPort("action"), cbf_filter.GetInputPort("nominal_action"))
    builder.Connect(scene_system.GetOutputPort("X_WE"), cbf_filter.GetInputPort("X_WE"))
    builder.Connect(obstacles_port, cbf_filter.GetInputPort("obstacles"))
    if filter_config.plant == "osc":
        builder.Connect(scene_system.GetOutputPort("V_WE"), cbf_filter.GetInputPort("V_WE"))
    builder.Connect(cbf_filter.GetOutputPort("safe_action"), scene_system.GetInputPort("action"))
    builder.ExportOutput(cbf_filter.GetOutputPort("status"), "filter_status")
    return cbf_filter


def AddRobotBody(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    cbf_filter: CbfQpFilter,
    *,
    tracker: EllipsoidTracker | None = None,
) -> RobotBodySource:
    """Adds RobotBodySource, named "robot_body", for the filter's body of parts (its config's
    robot_body: "gripper", or "arm" through the scene's MuJoCo model) from the scene's X_WE,
    gripper and q_arm. With `tracker` (carrying), a held target is one more part."""
    robot_body = cbf_filter.qp.config.robot_body
    source = builder.AddNamedSystem(
        "robot_body",
        RobotBodySource(
            robot_body,
            model=scene_system.scene.model if robot_body == "arm" else None,
            carrying=tracker is not None,
        ),
    )
    for name in ("X_WE", "gripper", "q_arm"):
        if source.HasInputPort(name):
            builder.Connect(scene_system.GetOutputPort(name), source.GetInputPort(name))
    if tracker is not None:
        builder.Connect(
            tracker.GetOutputPort("tracked_objects"), source.GetInputPort("tracked_objects")
        )
    builder.Connect(source.GetOutputPort("robot_body"), cbf_filter.GetInputPort("robot_body"))
    return source


def AddCarryingShape(
    builder: DiagramBuilder,
    scene_system: LiberoSceneSystem,
    tracker: EllipsoidTracker,
    cbf_filter: CbfQpFilter,
) -> EndEffectorShape:
    """Adds EndEffectorShape: the filter's end-effector ellipsoid grows to cover the target
    while the gripper holds it."""
    shape = builder.AddNamedSystem("end_effector_shape", EndEffectorShape())
    builder.Connect(scene_system.GetOutputPort("X_WE"), shape.GetInputPort("X_WE"))
    builder.Connect(scene_system.GetOutputPort("gripper"), shape.GetInputPort("gripper"))
    builder.Connect(tracker.GetOutputPort("tracked_objects"), shape.GetInputPort("tracked_objects"))
    builder.Connect(shape.GetOutputPort("ee_shape"), cbf_filter.GetInputPort("ee_shape"))
    return shape


def MakeSafeLiberoDiagram(
    method: str | MethodSpec,
    scene: LiberoScene,
    policy: LeafSystem,
    *,
    filter_config: CbfQpConfig | None = None,
    solver=None,
    tracker_config: TrackerConfig | None = None,
    noise: PerceptionNoise | None = None,
    read_grid=None,
    estimator_config: TargetEstimatorConfig | None = None,
    carrying_shape: bool = False,
    segmenter: str | Segmenter = "simulator",
    passive_attention: bool = False,
) -> Diagram:
    """The diagram of `method` (a registered name or spec) around `scene` and `policy`.

    `filter_config` defaults to LIBERO's gripper (libero_filter_config) with the method's
    obstacle-velocity choice; `read_grid` (methods that read attention; default:
    attention_reader(policy)) turns the policy's chunks into its agent-view attention grid.
    With `carrying_shape` (tracked methods), the end-effector ellipsoid grows to cover the
    target while the gripper holds it. Off by default: grown at the grasp, next to the
    neighbours, the larger ellipsoid can start inside an obstacle's and make the QP
    infeasible (benchmarks/results/HISTORY.md). `segmenter` (tracked methods) makes the
    tracker's masks: "simulator", "learned" or a Segmenter (MakeSegmenter).
    `passive_attention` (methods that do not read attention) adds the attention target
    estimator as an observer whose outputs feed nothing but the diagram's exports."""
    spec = method if isinstance(method, MethodSpec) else method_spec(method)
    if passive_attention and spec.reads_attention:
        raise ValueError(
            f"passive_attention is for methods that do not read attention; {spec.name!r} "
            "already exports target_estimate and attention (and its filter acts on them)"
        )
    builder = DiagramBuilder()
    scene_system = AddLiberoScene(builder, scene)
    AddPolicy(builder, scene_system, policy)

    def watch_attention(tracker=None):
        # Observer only: nothing in the control loop reads these systems' outputs.
        if tracker is None:
            tracker = AddEllipsoidTracker(
                builder, scene_system, segmenter=segmenter, config=tracker_config, noise=noise
            )
            builder.ExportOutput(tracker.GetOutputPort("tracked_objects"), "tracked_objects")
        extractor, estimator = AddAttentionTarget(
            builder, scene_system, policy, tracker,
            read_grid=read_grid or attention_reader(policy), estimator_config=estimator_config,
        )  # fmt: skip
        builder.ExportOutput(estimator.GetOutputPort("target_estimate"), "target_estimate")
        builder.ExportOutput(extractor.GetOutputPort("attention"), "attention")

    if not spec.filtered:
        builder.Connect(policy.GetOutputPort("action"), scene_system.GetInputPort("action"))
        if passive_attention:
            watch_attention()
        return builder.Build()
    if filter_config is None:
        filter_config = libero_filter_config(use_obstacle_velocity=spec.obstacle_velocity)
    elif filter_config.use_obstacle_velocity != spec.obstacle_velocity:
        raise ValueError(
            f"filter_config.use_obstacle_velocity={filter_config.use_obstacle_velocity} "
            f"contradicts method {spec.name!r}; choose the method for that setting (e.g. "
            f"{spec.name.removesuffix('_static')}_static for obstacles held still)"
        )
    body_parts = filter_config.robot_body != "end_effector"
    if spec.obstacles == "ground_truth_snapshot":
        obstacles = AddObstacleSnapshot(builder)
        cbf_filter = AddCbfQpFilter(
            builder, scene_system, policy, obstacles.GetOutputPort("obstacles"),
            filter_config=filter_config, solver=solver,
        )  # fmt: skip
        if body_parts:
            AddRobotBody(builder, scene_system, cbf_filter)
        if passive_attention:
            watch_attention()
        return builder.Build()
    tracker = AddEllipsoidTracker(
        builder, scene_system, segmenter=segmenter, config=tracker_config, noise=noise
    )
    estimator = extractor = None
    if spec.reads_attention:
        extractor, estimator = AddAttentionTarget(
            builder, scene_system, policy, tracker,
            read_grid=read_grid or attention_reader(policy), estimator_config=estimator_config,
        )  # fmt: skip
    obstacles = AddTrackedObstacles(builder, scene_system, tracker, target_estimator=estimator)
    cbf_filter = AddCbfQpFilter(
        builder, scene_system, policy, obstacles.GetOutputPort("obstacles"),
        filter_config=filter_config, solver=solver,
        ee_shape_input=carrying_shape and not body_parts,
    )  # fmt: skip
    if body_parts:
        AddRobotBody(builder, scene_system, cbf_filter, tracker=tracker if carrying_shape else None)
    elif carrying_shape:
        AddCarryingShape(builder, scene_system, tracker, cbf_filter)
    builder.ExportOutput(tracker.GetOutputPort("tracked_objects"), "tracked_objects")
    if spec.reads_attention:
        builder.ExportOutput(estimator.GetOutputPort("target_estimate"), "target_estimate")
        builder.ExportOutput(extractor.GetOutputPort("attention"), "attention")
    elif passive_attention:
        watch_attention(tracker)
    return builder.Build()
