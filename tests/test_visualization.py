"""Seeing what the filter does: the Meshcat drawing of a short LIBERO episode (in the diagram and
beside a built one), its HTML recording, episode videos read back, and the pieces they share."""

import dataclasses

import msgpack
import numpy as np
import pytest

from knows_drake.geometry import Ellipsoid


def _runner_class():
    from knows_drake.evaluation import EpisodeRunner

    return EpisodeRunner


def _unpack(packed: bytes) -> dict:
    return msgpack.unpackb(packed, raw=False)


def _translation(meshcat, path) -> np.ndarray:
    matrix = np.array(_unpack(meshcat._GetPackedTransform(path))["matrix"]).reshape(4, 4).T
    return matrix[:3, 3]


def _visible(meshcat, path) -> bool:
    return _unpack(meshcat._GetPackedProperty(path, "visible"))["value"]


def _plane_drawn(meshcat, path) -> tuple[np.ndarray, np.ndarray]:
    """(normal, centre) of a plane patch as Meshcat holds it: the patch's z axis and origin."""
    matrix = np.array(_unpack(meshcat._GetPackedTransform(path))["matrix"]).reshape(4, 4).T
    return matrix[:3, 2], matrix[:3, 3]


@pytest.fixture(scope="module")
def spatial_level_one():
    """Spatial task 0, level I, episode 0 cut to a few steps, its scene and the scripted
    expert (it needs no images: a naive episode renders nothing)."""
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
    from knows_drake.policies.scripted_expert import (
        ScriptedExpert,
        derive_plan,
        fixed_targets_from_scene,
    )
    from knows_drake.systems.scripted_expert import ScriptedExpertPolicy

    (scenario,) = episode_scenarios("spatial", 0, "I", episodes=(0,))
    scenario = dataclasses.replace(scenario, max_steps=6)
    scene = make_scene(scenario, image_size=128)
    plan = derive_plan(scenario.bddl_file)
    reset_scene(scene, scenario)

    def expert():
        return ScriptedExpertPolicy(
            ScriptedExpert(plan, fixed_targets=fixed_targets_from_scene(plan, scene))
        )

    yield scenario, scene, expert
    scene.close()


@pytest.mark.slow
def test_meshcat_visualizer_in_a_naive_diagram_draws_each_tick(spatial_level_one):
    from pydrake.geometry import Meshcat
    from pydrake.systems.framework import DiagramBuilder

    from knows_drake.benchmark.ground_truth import ground_truth_obstacle, libero_filter_config
    from knows_drake.diagrams.safelibero import (
        AddCbfQpFilter,
        AddLiberoScene,
        AddObstacleSnapshot,
        AddPolicy,
    )
    from knows_drake.systems.meshcat_visualizer import AddMeshcatVisualizer
    from knows_drake.values import CONTROL_PERIOD
    from knows_drake.visualization.meshcat_episode import MeshcatEpisodeRecorder

    scenario, scene, expert = spatial_level_one
    # The naive diagram, assembled in a builder so that the visualizer joins it.
    builder = DiagramBuilder()
    scene_system = AddLiberoScene(builder, scene)
    policy = expert()
    AddPolicy(builder, scene_system, policy)
    snapshot = AddObstacleSnapshot(builder)
    cbf_filter = AddCbfQpFilter(
        builder, scene_system, policy, snapshot.GetOutputPort("obstacles"),
        filter_config=libero_filter_config(),
    )  # fmt: skip
    meshcat = Meshcat()
    visualizer = AddMeshcatVisualizer(builder, meshcat)
    diagram = builder.Build()

    runner = _runner_class()("naive", diagram, scene, "expert")
    recorder = MeshcatEpisodeRecorder(meshcat, diagram)
    assert recorder.drawing is visualizer.drawing  # it publishes by itself
    recorder.begin(scenario)
    result = runner.run(scenario, on_step=recorder.on_step)
    assert result.error == "" and result.steps == scenario.max_steps

    prefix = visualizer.prefix
    obstacle = scenario.active_obstacle
    for path in (
        "body/end_effector/shape/free",
        f"objects/{obstacle}/shape/obstacle",
        "actions/nominal/shaft/body",
        "actions/filtered/head/cone",
        f"planes/{obstacle}/active",
    ):
        assert meshcat.HasPath(f"{prefix}/{path}"), path
    # The obstacle is drawn where the naive snapshot put it, in its role's colour only.
    expected = ground_truth_obstacle(scene, obstacle).ellipsoid  # the obstacle has not moved
    np.testing.assert_allclose(
        _translation(meshcat, f"{prefix}/objects/{obstacle}"), expected.center, atol=2e-3
    )
    assert _visible(meshcat, f"{prefix}/objects/{obstacle}/shape/obstacle")
    assert not _visible(meshcat, f"{prefix}/objects/{obstacle}/shape/spared")
    scale = _unpack(meshcat._GetPackedProperty(f"{prefix}/objects/{obstacle}/shape", "scale"))
    np.testing.assert_allclose(sorted(scale["value"]), sorted(expected.semi_axes), atol=1e-4)
    drawn = _unpack(meshcat._GetPackedObject(f"{prefix}/body/end_effector/shape/free"))
    assert drawn["object"]["geometries"][0]["type"] == "SphereGeometry"
    # The end-effector ellipsoid is the filter's, where the gripper is after the last step.
    X_WE = scene.X_WE()
    robot = cbf_filter.qp.end_effector_ellipsoid(X_WE.translation, X_WE.rotation)
    np.testing.assert_allclose(
        _translation(meshcat, f"{prefix}/body/end_effector"), robot.center, atol=1e-9
    )

    # The recording: one animation frame per control step, inlined into a page with no server.
    path = recorder.finish()
    assert path is None
    html = meshcat.StaticHtml()
    assert "three" in html.lower() and 'src="http' not in html  # nothing to fetch
    animation = meshcat.get_mutable_recording()
    assert animation.frames_per_second() == pytest.approx(1 / CONTROL_PERIOD)
    assert animation.frame(scenario.max_steps * CONTROL_PERIOD) == scenario.max_steps


@pytest.mark.slow
def test_episode_visualization_beside_a_built_diagram_records_html_and_video(
    spatial_level_one, tmp_path
):
    from pydrake.geometry import Meshcat

    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.visualization import EpisodeVisualization
    from knows_drake.visualization.video import read_video

    scenario, scene, expert = spatial_level_one
    diagram = MakeSafeLiberoDiagram("tracked_oracle", scene, expert())
    runner = _runner_class()("tracked_oracle", diagram, scene, "expert")
    meshcat = Meshcat()
    viz = EpisodeVisualization(
        meshcat=meshcat, html_path=tmp_path / "{stem}.html", video_dir=tmp_path / "videos"
    )
    result = viz.run(runner, scenario)
    assert result.error == "" and viz.errors == []

    html, video = viz.written
    assert html.name == "tracked_oracle_spatial_0_I_0.html" and html.stat().st_size > 100_000
    assert "<script" in html.read_text()[:200_000]
    # Tracked objects, the task's target and destination in their roles, every obstacle.
    prefix = "/knows"
    assert _visible(meshcat, f"{prefix}/objects/{scenario.target_object}/shape/target")
    assert _visible(meshcat, f"{prefix}/objects/{scenario.destination}/shape/destination")
    assert _visible(meshcat, f"{prefix}/objects/{scenario.active_obstacle}/shape/obstacle")
    assert meshcat.HasPath(f"{prefix}/scene/table")

    # The tracker renders both cameras at every tick: every step has its frame within the
    # budget, from the tracker's images. The episode runs no tick at its last step, but the
    # Meshcat drawing reads it (drawn before the video): the last frame is free too.
    frames, width, height = read_video(video)
    assert (width, height) == (512, 256 + 80)
    steps = viz.last_video.frame_steps
    assert frames == len(steps) and result.steps == scenario.max_steps
    assert steps[: result.steps - 1] == list(range(1, result.steps))
    assert viz.last_video.renders == 0


@pytest.mark.slow
def test_video_of_a_method_that_renders_nothing(spatial_level_one, tmp_path):
    """The naive method renders no camera: by default the video renders only the frames that
    fit its budget (the first step's among them), stamped with their steps; with stride 1 it
    renders every step."""
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.visualization import EpisodeVisualization
    from knows_drake.visualization.video import frame_times, read_video

    scenario, scene, expert = spatial_level_one
    diagram = MakeSafeLiberoDiagram("naive", scene, expert())
    runner = _runner_class()("naive", diagram, scene, "expert")
    qp = diagram.GetSubsystemByName("cbf_qp_filter").qp
    solve, solves = qp.filter, []
    qp.filter = lambda *args, **kwargs: solves.append(1) or solve(*args, **kwargs)
    for options in ({}, {"stride": 1}):
        viz = EpisodeVisualization(video_dir=tmp_path / str(len(options)), video_options=options)
        solves.clear()
        result = viz.run(runner, scenario)
        assert result.error == "" and viz.errors == []
        # One filter step per tick the episode runs: the video evaluates none of its own
        # (not the tick after the last step, which the episode never runs).
        assert len(solves) == result.steps
        video = viz.last_video
        (path,) = viz.written
        assert read_video(path) == (video.frames, 512, 336)
        np.testing.assert_allclose(frame_times(path), (np.array(video.frame_steps) - 1) / 20)
        assert video.frame_steps[0] == 1 and video.renders == 2 * video.frames
        if options:
            assert video.frame_steps == list(range(1, result.steps + 1))
        else:
            assert video.frames < result.steps


def test_video_writer_round_trip(tmp_path):
    """Frames written through EpisodeVideo.write come back with their count and size."""
    from knows_drake.visualization.video import EpisodeVideo, frame_times, read_video

    class NoDiagram:  # a diagram with none of SafeLIBERO's parts
        def HasSubsystemNamed(self, name):
            return False

    video = EpisodeVideo(tmp_path / "v.mp4", NoDiagram(), view_size=64, strip_height=32)
    rng = np.random.default_rng(0)
    for _ in range(7):
        video.write(rng.integers(0, 255, (video.height, video.width, 3), dtype=np.uint8))
    path = video.close()
    assert read_video(path) == (7, 128, 96)

    # A frame every 4 control steps plays at 20 / 4 fps: real time.
    import av

    video = EpisodeVideo(tmp_path / "s.mp4", NoDiagram(), view_size=64, strip_height=32, stride=4)
    video.write(np.zeros((video.height, video.width, 3), np.uint8))
    with av.open(str(video.close())) as container:
        assert container.streams.video[0].average_rate == 5

    # Frames stamped with their control steps play in real time, however they are spaced.
    video = EpisodeVideo(tmp_path / "t.mp4", NoDiagram(), view_size=64, strip_height=32)
    for step in (1, 2, 5, 13):
        video.write(np.zeros((video.height, video.width, 3), np.uint8), step)
    with pytest.raises(ValueError, match="not after"):
        video.write(np.zeros((video.height, video.width, 3), np.uint8), 13)
    path = video.close()
    assert read_video(path) == (4, 128, 96) and video.frame_steps == [1, 2, 5, 13]
    np.testing.assert_allclose(frame_times(path), [0.0, 0.05, 0.2, 0.6])


class _StepClock:
    """A (CPU, wall) clock that moves only when the test spends time on it: the choice of
    frames is then exact, whatever else loads the machine."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now, self.now

    def spend(self, seconds):
        self.now += seconds


class _BusyScene:
    """A scene stand-in whose renders cost `render_s`, except at the steps where something
    rendered its cameras already (`rendered`)."""

    def __init__(self, clock, render_s, prerendered_every):
        from knows_drake.values import CameraInfo, Pose

        K = np.array([[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]])
        self.info = CameraInfo("c", 64, 64, 77.0, K, Pose(np.zeros(3), np.eye(3)),
                               Pose(np.zeros(3), np.eye(3)), 0.01, 10.0)  # fmt: skip
        self.clock, self.render_s, self.every, self.step = clock, render_s, prerendered_every, 0

    def rendered(self, camera):
        return self.step % self.every == 0

    def rgb(self, camera):
        if not self.rendered(camera):
            self.clock.spend(self.render_s)
        return np.zeros((64, 64, 3), np.uint8)

    def camera_info(self, camera):
        return self.info


def test_video_frames_fit_the_budget_and_take_the_steps_already_rendered(tmp_path):
    """By default the video writes a frame where its cost keeps its own time within the budget:
    the first step, every step whose cameras are rendered already (they cost the overlays
    alone), and between them as the budget allows; the video plays in real time."""
    from knows_drake.visualization.video import EpisodeVideo, frame_times, read_video

    class NoDiagram:
        def HasSubsystemNamed(self, name):
            return False

    class Context:
        def get_time(self):
            return 0.0

    clock = _StepClock()  # overlays and encoding cost nothing on it: renders alone count
    scene = _BusyScene(clock, render_s=0.02, prerendered_every=5)  # 2 renders: 40 ms a frame
    video = EpisodeVideo(tmp_path / "b.mp4", NoDiagram(), view_size=64, strip_height=32,
                         budget=0.2, clock=clock)  # fmt: skip
    steps = 80
    for step in range(1, steps + 1):
        scene.step = step
        clock.spend(0.01)  # the episode's own step: 10 ms
        video.on_step(step, scene, Context())
    path = video.close()
    assert read_video(path) == (video.frames, 128, 96)
    np.testing.assert_allclose(frame_times(path), (np.array(video.frame_steps) - 1) / 20)
    taken = set(video.frame_steps)
    assert 1 in taken
    free = {s for s in range(1, steps + 1) if s % 5 == 0}
    # The first frame's renders (40 ms) are paid for once 0.2 of the episode's own time covers
    # them (step 20); from then on every step already rendered has its frame.
    assert {s for s in free if s >= 20} <= taken
    assert not {s for s in free if s < 20} & taken
    # A frame that renders fits each time 0.2 of the episode's time has paid for another.
    costly = taken - free - {1}
    assert 0 < len(costly) < 0.3 * (steps - len(free))
    assert video.renders == 2 * len(taken - free)
    own = video.cpu_s["rendering"] + video.cpu_s["drawing"] + video.cpu_s["encoding"]
    assert own <= 0.2 * steps * 0.01 + 0.04 + 1e-9  # the budget, give or take the first frame
    assert video.wall_s == video.cpu_s


def test_roles_first_match_wins():
    from knows_drake.visualization.roles import object_roles

    roles = object_roles(
        ["bowl", "plate", "mug", "box"], obstacle_names=["mug", "bowl"], target="bowl",
        destination="plate",
    )  # fmt: skip
    assert roles == {"bowl": "obstacle", "plate": "destination", "mug": "obstacle",
                     "box": "spared"}  # fmt: skip


def test_silhouette_outline_of_a_sphere_in_front_of_a_camera():
    from knows_drake.values import CameraInfo, Pose
    from knows_drake.visualization.video import outline, silhouette_labels

    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    camera = CameraInfo("c", 64, 64, 65.0, K, Pose(np.zeros(3), np.eye(3)),
                        Pose(np.zeros(3), np.eye(3)), 0.01, 10.0)  # fmt: skip
    sphere = Ellipsoid.sphere([0.0, 0.0, 1.0], 0.2)  # radius 10 px at the image centre
    labels = silhouette_labels({"ball": sphere}, camera)
    inside = labels == 0
    assert inside[32, 32] and not inside[0, 0]
    assert abs(inside.sum() - np.pi * (50 * 0.2 / np.sqrt(1 - 0.2**2)) ** 2) < 40
    edge = outline(labels)
    assert edge.sum() > 0 and not edge[32, 32]


def test_separating_point_lies_between_the_ellipsoids():
    from knows_drake.cbf.barrier import barrier_value, separating_normal
    from knows_drake.visualization.meshcat_drawing import separating_point

    robot = Ellipsoid.sphere([0.3, 0.0, 0.0], 0.05)
    obstacle = Ellipsoid(np.zeros(3), np.eye(3), np.array([0.1, 0.05, 0.05]))
    n = separating_normal(robot, obstacle)
    p = separating_point(robot, obstacle, n)
    np.testing.assert_allclose(n, [1, 0, 0], atol=1e-4)
    np.testing.assert_allclose(p, [0.175, 0, 0], atol=1e-4)  # halfway between 0.1 and 0.25
    assert barrier_value(robot, obstacle, n) == pytest.approx(0.15, abs=1e-4)


def test_wilson_interval_and_table1_figure(tmp_path):
    from knows_drake.visualization.tables import level_rates, table1_figure, wilson_interval

    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(0, 80)
    assert low == 0.0 and high == pytest.approx(0.0458, abs=1e-4)  # not empty at 0
    low, high = wilson_interval(44, 80)
    assert low == pytest.approx(0.4412, abs=1e-3) and high == pytest.approx(0.6542, abs=1e-3)

    def row(level, method, success, collision, error=""):
        return dict(level=level, method=method, success=success, collision=collision,
                    safe_success=success and not collision, error=error, suite="spatial",
                    task_index=0, policy="expert")  # fmt: skip

    rows = [
        row("I", "naive", True, False),
        row("I", "naive", False, True),
        row("II", "no_cbf", True, True),
        row("II", "no_cbf", True, True, error="boom"),
    ]
    rates = level_rates(rows)
    assert rates["I", "naive"]["SSR"].count == 1 and rates["II", "no_cbf"]["CR"].episodes == 1
    path = table1_figure(rows, tmp_path / "t1.png", title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_drawing_shows_each_robot_part_and_the_nearest_parts_plane():
    """A robot body of several parts draws each one; an obstacle's plane is the one the
    filter's status carries for the part nearest to it, drawn only while its barrier is within
    range (even where it is not the best separating plane: the drawing recomputes nothing)."""
    from pydrake.geometry import Meshcat
    from pydrake.math import RigidTransform

    from knows_drake.cbf import FilterStatus, Obstacle, SeparatingPlanes
    from knows_drake.values import RobotBody, RobotPart
    from knows_drake.visualization.meshcat_drawing import MeshcatFilterDrawing
    from knows_drake.visualization.probe import FilterView

    hand = Ellipsoid.sphere([0.0, 0.0, 0.3], 0.05)
    finger = Ellipsoid.sphere([0.0, 0.0, 0.2], 0.02)
    body = RobotBody(parts=(RobotPart("hand", hand, np.eye(6)), RobotPart("finger1", finger,
                                                                          np.eye(6))))  # fmt: skip
    mug = Obstacle("mug", Ellipsoid.sphere([0.0, 0.0, 0.1], 0.04))
    meshcat = Meshcat()
    drawing = MeshcatFilterDrawing(meshcat)

    # The filter's planes per (part, obstacle): the hand's, and the finger's (nearest), whose
    # normal is tilted 0.2 rad from the best separating one (+z).
    tilted = np.array([np.sin(0.2), 0.0, np.cos(0.2)])
    planes = SeparatingPlanes(
        normals=np.array([[0.0, 0.0, 1.0], tilted]),
        part_centers=np.array([hand.center, finger.center]),
        part_shapes=np.array([hand.shape_matrix, finger.shape_matrix]),
        obstacle_centers=np.array([mug.ellipsoid.center]),
        obstacle_shapes=np.array([mug.ellipsoid.shape_matrix]),
    )

    def view(time, h, with_planes=True):
        status = FilterStatus(
            obstacle_names=("mug",), barrier_values=(h,), active_obstacles=("mug",),
            part_names=("hand", "finger1"), barrier_parts=("finger1",),
            planes=planes if with_planes else None,
        )  # fmt: skip
        return FilterView(
            time=time, X_WE=RigidTransform([0.0, 0.0, 0.3]), ee_shape=None,
            nominal_action=np.array([0, 0, -1.0, 0, 0, 0, -1]),
            safe_action=np.array([0, 0, -0.2, 0, 0, 0, -1]),
            filter_status=status, obstacles=(mug,), tracked_objects=(), target_estimate=None,
            attention=None, robot_body=body,
        )  # fmt: skip

    drawing.Draw(view(0.0, 0.5))  # far: no plane
    assert not _visible(meshcat, "/knows/planes/mug")
    drawing.Draw(view(0.05, 0.04))
    for part in ("hand", "finger1"):
        assert _visible(meshcat, f"/knows/body/{part}/shape/free")
    assert _visible(meshcat, "/knows/planes/mug") and _visible(meshcat, "/knows/planes/mug/active")
    # Through the midpoint of the support points along it: the finger's (radius 2 cm, at
    # z = 0.2) and the mug's (radius 4 cm, at z = 0.1).
    normal, centre = _plane_drawn(meshcat, "/knows/planes/mug")
    np.testing.assert_allclose(normal, tilted, atol=1e-12)
    np.testing.assert_allclose(centre, [0, 0, 0.15] + 0.01 * tilted, atol=1e-12)
    drawing.Draw(view(0.1, 0.04, with_planes=False))  # a status without planes: none drawn
    assert not _visible(meshcat, "/knows/planes/mug")
    # The filtered arrow is shorter than the nominal one: the scale of its shaft.
    shaft = _unpack(meshcat._GetPackedProperty("/knows/actions/filtered/shaft", "scale"))
    assert shaft["value"][2] == pytest.approx(0.2 * 0.05 * 4.0)


def test_meshcat_draws_the_hyperplane_the_filter_carries():
    """In the filter demo's closed loop (a kinematic end effector steered around two obstacles)
    with the visualizer in the diagram, each tick's drawn plane is the filter's: the normal it
    carries into the tick (its discrete state) refined at the current pose, as the filter
    computes it from that state, through the point halfway between the tangent planes h apart."""
    from pydrake.common.value import AbstractValue
    from pydrake.geometry import Meshcat
    from pydrake.math import RigidTransform
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource

    from knows_drake.cbf import CbfQp
    from knows_drake.diagrams.filter_demo import FilterDemoScenario
    from knows_drake.systems.cbf_qp_filter import CbfQpFilter
    from knows_drake.systems.kinematic import GoalReachingPolicy, KinematicEndEffector
    from knows_drake.systems.meshcat_visualizer import EpisodeMeshcatVisualizer

    scenario = FilterDemoScenario()
    period = scenario.control_period
    obstacles = tuple(spec.to_obstacle() for spec in scenario.obstacles)
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(obstacles)))
    end_effector = builder.AddSystem(
        KinematicEndEffector(RigidTransform(scenario.p_WE0), control_period=period)
    )
    policy = builder.AddSystem(GoalReachingPolicy(scenario.p_WG))
    cbf = builder.AddSystem(CbfQpFilter(scenario.filter, control_period=period))
    meshcat = Meshcat()
    visualizer = builder.AddSystem(
        EpisodeMeshcatVisualizer(meshcat, filter_config=scenario.filter, plane_range=1.0)
    )
    X_WE = end_effector.GetOutputPort("X_WE")
    for port, system, name in (
        (X_WE, policy, "X_WE"), (X_WE, cbf, "X_WE"), (X_WE, visualizer, "X_WE"),
        (policy.GetOutputPort("nominal_action"), cbf, "nominal_action"),
        (policy.GetOutputPort("nominal_action"), visualizer, "nominal_action"),
        (source.get_output_port(), cbf, "obstacles"),
        (source.get_output_port(), visualizer, "obstacles"),
        (cbf.GetOutputPort("safe_action"), end_effector, "action"),
        (cbf.GetOutputPort("safe_action"), visualizer, "safe_action"),
        (cbf.GetOutputPort("status"), visualizer, "filter_status"),
    ):  # fmt: skip
        builder.Connect(port, system.GetInputPort(name))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    steered = 0
    for step in range(1, 41):
        # The publish at this tick has drawn it; its updates (the normals carried on) follow.
        simulator.AdvanceTo(step * period)
        context = simulator.get_context()
        status = cbf.GetOutputPort("status").Eval(cbf.GetMyContextFromRoot(context))
        carried = cbf.carried_normals(context)
        assert set(carried) == {o.name for o in obstacles}  # from the ticks before
        steered += status.certificate != "nominal"
        # The filter's planes come from the normals it carries: the same inputs and carried
        # normals give the same planes, bit for bit.
        X = X_WE.Eval(end_effector.GetMyContextFromRoot(context))
        nominal = policy.GetOutputPort("nominal_action").Eval(policy.GetMyContextFromRoot(context))
        replay = CbfQp(scenario.filter).filter(
            nominal, X.translation(), X.rotation().matrix(), obstacles, carried
        )
        np.testing.assert_array_equal(replay.status.planes.normals, status.planes.normals)
        robot = cbf.qp.end_effector_ellipsoid(X.translation(), X.rotation().matrix())
        for obstacle in obstacles:
            n, point = status.plane(obstacle.name)
            normal, centre = _plane_drawn(meshcat, f"{visualizer.prefix}/planes/{obstacle.name}")
            np.testing.assert_allclose(normal, n, atol=1e-12)
            np.testing.assert_allclose(centre, point, atol=1e-12)
            # The plane lies halfway between the tangent planes, h + margin apart.
            gap = [np.sqrt(n @ e.shape_matrix @ n) for e in (robot, obstacle.ellipsoid)]
            h = status.barrier_values[status.obstacle_names.index(obstacle.name)]
            assert n @ (robot.center - point) - gap[0] == pytest.approx(
                (h + scenario.filter.safety_margin) / 2, abs=1e-12
            )
            assert n @ (point - obstacle.ellipsoid.center) - gap[1] == pytest.approx(
                (h + scenario.filter.safety_margin) / 2, abs=1e-12
            )
    assert steered > 0  # the filter did steer: its planes mattered


def test_run_command_watches_episodes_in_its_own_process():
    import argparse

    from knows_drake import run

    with pytest.raises(SystemExit):  # Meshcat and videos are made where the episodes run
        run.parse_args(["--policy", "expert", "--workers", "2", "--video", "out"])
    options = run.parse_args(["--policy", "expert", "--meshcat", "--meshcat-html", "e.html"])
    assert options.workers == 1
    assert run.watching(argparse.Namespace(meshcat=False, meshcat_html=None, video="out"))
    assert not run.watching(argparse.Namespace(meshcat=False, meshcat_html=None, video=None))
