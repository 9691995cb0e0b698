"""Perception on real LIBERO renderings, and the EllipsoidTracker system in a diagram.

Rendering is slow on CPU: each test renders a handful of frames at 128 px.
"""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import LeafSystem

from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid
from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
from knows_drake.evaluation import privileged_targets
from knows_drake.perception import (
    CameraFrame,
    ObjectEllipsoidTracker,
    SimulatorSegmenter,
    TrackStatus,
)
from knows_drake.values import CONTROL_PERIOD


@pytest.fixture(scope="module")
def spatial():
    scenario = episode_scenarios("spatial", 0, "I", [0])[0]
    scene = make_scene(scenario, image_size=128)
    yield scenario, scene
    scene.close()


def observe(scene, segmenter):
    frames, masks = [], {}
    for camera in scene.camera_names:
        info = scene.camera_info(camera)
        frames.append(CameraFrame.from_camera_info(info, scene.depth(camera), scene.rgb(camera)))
        masks[camera] = segmenter.segment(camera, segmentation=scene.segmentation(camera))
    return frames, masks


def test_fitted_ellipsoids_match_the_objects_geometry(spatial):
    scenario, scene = spatial
    reset_scene(scene, scenario)
    segmenter = SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    state = ObjectEllipsoidTracker().initialize(*observe(scene, segmenter))
    fitted = [t for t in state.tracks if t.ellipsoid is not None]
    assert {t.label for t in fitted} >= {"akita_black_bowl_1", "plate_1", scenario.active_obstacle}
    enclosed = []
    for track in fitted:
        truth = ground_truth_ellipsoid(scene, track.label)
        points = scene.geometry_points(track.label)
        assert np.linalg.norm(track.center - truth.center) < 0.03, track.label
        enclosed.append(track.ellipsoid.contains(points).mean())
    # Cameras see only near sides: the far corners of boxes stay outside (see the benchmark).
    assert np.median(enclosed) > 0.6
    parked = set(scenario.obstacle_names) - {scenario.active_obstacle}
    for name in parked:  # 10 m away: seen by no camera, so no ellipsoid
        assert state.track(name).status is TrackStatus.NOT_VISIBLE


class ConstantAction(LeafSystem):
    """Moves the arm (and the wrist camera) a little every tick."""

    def __init__(self, action):
        super().__init__()
        self.DeclareVectorOutputPort(
            "action", 7, lambda c, o: o.SetFromVector(action), {self.nothing_ticket()}
        )


def test_tracker_system_adds_no_lag_and_updates_once_per_tick(spatial):
    scenario, scene = spatial
    action = np.array([0.3, 0.2, -0.3, 0, 0, 0, -1.0])
    diagram = MakeSafeLiberoDiagram("tracked_oracle", scene, ConstantAction(action))
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    scene_system = diagram.GetSubsystemByName("scene")
    tracker_system = diagram.GetSubsystemByName("ellipsoid_tracker")
    reset_scene(scene, scenario)
    scene_system.AdoptScene(context)
    diagram.GetSubsystemByName("tracked_obstacles").SetExcluded(
        diagram.GetSubsystemByName("tracked_obstacles").GetMyMutableContextFromRoot(context),
        privileged_targets(scenario),
    )
    segmenter = SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    reference = ObjectEllipsoidTracker()
    state = reference.initialize(*observe(scene, segmenter), 0.0)  # the images at step 0
    simulator.Initialize()  # runs the t = 0 events: the fit, the first env step
    tracks_port = diagram.GetOutputPort("tracked_objects")
    for k in range(1, 5):
        simulator.AdvanceTo(k * CONTROL_PERIOD)  # the events of t_k are still pending
        synced = scene_system.SyncScene(context)
        assert synced.step_count == k
        state = reference.update(state, *observe(synced, segmenter), k * CONTROL_PERIOD)
        tracks = tracks_port.Eval(context)  # from the images at step k: no lag
        for ours, theirs in zip(tracks, state.tracks, strict=True):
            assert ours.status == theirs.status
            if theirs.ellipsoid is not None:
                np.testing.assert_array_equal(ours.center, theirs.center)
        stored = tracker_system.GetTrackerState(tracker_system.GetMyContextFromRoot(context))
        assert stored.time == pytest.approx((k - 1) * CONTROL_PERIOD)  # one update per tick
    moved = state.track("akita_black_bowl_1")
    assert moved.status is TrackStatus.TRACKED


@pytest.mark.parametrize("method", ["tracked_oracle", "tracked_obstacle"])
def test_tracked_oracle_episode_keeps_targets_out_of_the_obstacles(method):
    scenario = dataclasses.replace(episode_scenarios("spatial", 0, "III", [0])[0], max_steps=6)
    from knows_drake import evaluation

    options = evaluation.EvaluationOptions(
        suite="spatial", task=0, level="III", methods=(method,), episodes=(0,)
    )
    runner = evaluation.episode_runner(method, scenario, options)
    seen = []

    def on_step(step, scene, context):
        status = runner.diagram.GetOutputPort("filter_status").Eval(context)
        seen.append(status)

    result = runner.run(scenario, on_step=on_step)
    assert result.error == "" and result.steps == 6
    assert np.isfinite(result.filter_ms_median)
    obstacles = runner.diagram.GetSubsystemByName("tracked_obstacles")
    names = [
        o.name
        for o in obstacles.GetOutputPort("obstacles").Eval(
            obstacles.GetMyContextFromRoot(runner.simulator.get_context())
        )
    ]
    assert scenario.active_obstacle in names
    assert not set(privileged_targets(scenario)) & set(names)
    if method == "tracked_oracle":  # the target's neighbours too (the other bowl, ramekin, ...)
        assert len(names) > 2
    else:  # the ablation: the benchmark's obstacle alone
        assert names == [scenario.active_obstacle]
    assert all(not s.emergency_stop for s in seen)


def test_the_runner_builds_each_tracker_with_the_chosen_far_side(spatial):
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import RunnerCache

    scenario, scene = spatial
    cache = RunnerCache()
    cache.scenes[(scenario.scene_key, 128)] = scene  # the fixture's scene, not a second one
    for side in ("mirrored", "visible"):
        options = EvaluationOptions(policy="expert", hidden_side=side, image_size=128)
        runner = cache.episode_runner("tracked_oracle", scenario, options)
        assert runner.diagram.GetSubsystemByName("ellipsoid_tracker").config.hidden_side == side


def test_the_scenes_end_effector_moves_as_the_osc_response_model_says(spatial):
    # From rest, a commanded 25 mm step is realised at about alpha = 13 % within its own step;
    # the next, with no command, by the velocity E carried (beta v); V_WE is that velocity.
    from knows_drake.cbf.osc_response import OscResponse

    scenario, scene = spatial
    scene.reset(scenario.init_state)
    for _ in range(10):  # settle
        scene.step([0, 0, 0, 0, 0, 0, -1])
    response = OscResponse()
    command = np.array([0.025, 0.0, 0.0])
    p0 = scene.X_WE().translation
    v0 = scene.end_effector_velocity()[:3]
    scene.step([0.5, 0, 0, 0, 0, 0, -1])
    p1, v1 = scene.X_WE().translation, scene.end_effector_velocity()[:3]
    np.testing.assert_allclose(p1 - p0, response.step(command, v0), atol=0.6e-3)
    scene.step([0, 0, 0, 0, 0, 0, -1])
    p2 = scene.X_WE().translation
    np.testing.assert_allclose(p2 - p1, response.step(np.zeros(3), v1), atol=0.6e-3)
    assert v1[0] > 0.05  # it carries the motion on
    scene.reset(scenario.init_state)  # as the module's other tests expect it


def test_the_osc_plant_reads_the_scenes_end_effector_velocity(spatial):
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import RunnerCache

    scenario, scene = spatial
    cache = RunnerCache()
    cache.scenes[(scenario.scene_key, 128)] = scene
    for plant in ("osc", "kinematic"):
        options = EvaluationOptions(policy="expert", plant=plant, image_size=128)
        diagram = cache.episode_runner("naive", scenario, options).diagram
        cbf_filter = diagram.GetSubsystemByName("cbf_qp_filter")
        assert cbf_filter.qp.config.plant == plant
        context = diagram.CreateDefaultContext()
        if plant == "osc":  # connected to the scene's V_WE
            port = cbf_filter.GetInputPort("V_WE")
            assert port.HasValue(cbf_filter.GetMyContextFromRoot(context))
        else:
            assert not cbf_filter.HasInputPort("V_WE")


def test_the_runner_builds_each_filter_with_the_chosen_recovery_step(spatial):
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import RunnerCache

    scenario, scene = spatial
    cache = RunnerCache()
    cache.scenes[(scenario.scene_key, 128)] = scene
    for recovery in (0.003, 0.0):
        options = EvaluationOptions(policy="expert", recovery_step=recovery, image_size=128)
        runner = cache.episode_runner("naive", scenario, options)
        assert runner.diagram.GetSubsystemByName("cbf_qp_filter").qp.config.recovery_step == (
            recovery
        )
