"""The learned segmenter: classes, instance naming, weights, the frame renderer, and the shipped
model on real rendered LIBERO frames."""

import dataclasses
import json

import numpy as np
import pytest

from knows_drake.perception.learned import (
    DEFAULT_WEIGHTS,
    SEGMENTER_CLASSES,
    LearnedSegmenter,
    provenance_path,
    read_provenance,
    segmenter_class,
    segmenter_setting,
)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    """A small network with its initial weights, exported as training exports."""
    import torch

    from knows_drake.perception.segmenter_net import SegmenterNet
    from knows_drake.perception.segmenter_training import export

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("segmenter") / "random.pt"
    network = SegmenterNet(len(SEGMENTER_CLASSES), (4, 8, 8, 8))
    export(torch, network, (4, 8, 8, 8), path, dict(steps=0))
    return path


def test_every_benchmark_object_has_a_class():
    from knows_drake.benchmark.bddl import parse_bddl
    from knows_drake.benchmark.scenarios import episode_scenarios
    from knows_drake.benchmark.tasks import SAFELIBERO_LEVELS, SUITES

    categories = set()
    for suite in SUITES:
        for task in range(4):
            for level in SAFELIBERO_LEVELS:
                scenario = episode_scenarios(suite, task, level, [0])[0]
                categories |= {o.category for o in parse_bddl(scenario.bddl_file).objects}
    assert {c: segmenter_class(c) for c in categories if segmenter_class(c) is None} == {}
    # the obstacles look like the LIBERO objects they are made of: one class
    assert segmenter_class("kd_milk_obstacle") == segmenter_class("milk") == "milk"
    assert segmenter_class("kd_red_coffee_mug_obstacle") == "red_coffee_mug"
    assert segmenter_class("wooden_cabinet") is None


class _Camera:
    """A camera looking straight down from 1 m: pixel (u, v) at depth z is (u, v) * z / 200."""

    near, far = 0.01, 10.0

    def back_project(self, u, v, depth):
        return np.stack([u * depth / 200.0, v * depth / 200.0, 1.0 - depth], axis=1)


def test_objects_named_through_the_task(random_weights):
    bowl = SEGMENTER_CLASSES.index("akita_black_bowl")
    plate = SEGMENTER_CLASSES.index("plate")
    ketchup = SEGMENTER_CLASSES.index("ketchup")
    objects = {"bowl_1": "akita_black_bowl", "bowl_2": "akita_black_bowl", "plate_1": "plate"}
    # bowl_1's region lies right of bowl_2's (larger x)
    segmenter = LearnedSegmenter(
        objects, weights=random_weights, priors={"bowl_1": (0.25, 0.05), "bowl_2": (0.05, 0.05)}
    )
    classes = np.zeros((32, 64), dtype=np.int32)
    classes[5:15, 45:60] = bowl  # right: near bowl_1's region
    classes[5:15, 5:20] = bowl  # left: bowl_2
    classes[5:9, 38:42] = bowl  # a small piece beside the right bowl: joins it
    classes[20:30, 20:40] = plate
    classes[28:30, 60:63] = plate  # a speck: too small for the plate (keep_fraction)
    classes[20:25, 50:55] = ketchup  # no ketchup in this task: dropped
    depth = np.ones(classes.shape)
    masks = segmenter.masks_from_classes(classes, depth=depth, camera_info=_Camera())
    assert masks.labels == ("bowl_1", "bowl_2", "plate_1")
    assert masks.mask("bowl_1")[10, 50] and masks.mask("bowl_1")[6, 40]
    assert masks.mask("bowl_2")[10, 10]
    assert masks.pixel_counts() == {"bowl_1": 150 + 16, "bowl_2": 150, "plate_1": 200}
    # without depth and pose: named left to right, in label order
    masks = segmenter.masks_from_classes(classes)
    assert masks.mask("bowl_1")[10, 10] and masks.mask("bowl_2")[10, 50]


def test_edge_pixels_that_bleed_onto_the_background_are_dropped(random_weights):
    plate = SEGMENTER_CLASSES.index("plate")
    classes = np.zeros((32, 32), dtype=np.int32)
    classes[8:24, 8:24] = plate
    depth = np.full(classes.shape, 1.5)  # the table behind
    depth[9:24, 8:24] = 1.0  # the plate; its mask's top row bleeds onto the table
    depth[12:20, 8] = 0.6  # and part of its left column onto something in front
    trimmed = LearnedSegmenter({"plate_1": "plate"}, weights=random_weights)
    mask = trimmed.masks_from_classes(classes, depth=depth, camera_info=_Camera()).mask("plate_1")
    assert not mask[8, 8:24].any() and not mask[12:20, 8].any()
    assert mask[9:24, 9:24].all() and mask[9:12, 8].all()  # the plate's own pixels stay
    kept = LearnedSegmenter({"plate_1": "plate"}, weights=random_weights, depth_edge_m=None)
    assert kept.masks_from_classes(classes, depth=depth).pixel_counts() == {"plate_1": 256}
    assert trimmed.masks_from_classes(classes).pixel_counts() == {"plate_1": 256}  # no depth


def test_mask_pixels_on_the_supporting_surface_are_dropped(random_weights):
    plate = SEGMENTER_CLASSES.index("plate")
    classes = np.zeros((32, 32), dtype=np.int32)
    classes[8:24, 8:24] = plate
    depth = np.full(classes.shape, 1.0)  # the table, at height 0 (_Camera: height 1 - depth)
    depth[9:23, 9:23] = 0.985  # the plate, 1.5 cm high; its mask's edges bleed onto the table
    trimmed = LearnedSegmenter({"plate_1": "plate"}, weights=random_weights)
    mask = trimmed.masks_from_classes(classes, depth=depth, camera_info=_Camera()).mask("plate_1")
    assert mask[9:23, 9:23].all() and mask.sum() == 14 * 14  # the table's ring is not the plate
    kept = LearnedSegmenter({"plate_1": "plate"}, weights=random_weights, support_band_m=None)
    masks = kept.masks_from_classes(classes, depth=depth, camera_info=_Camera())
    assert masks.pixel_counts() == {"plate_1": 256}
    depth[8:24, 8:24] = 1.0  # a mask all at the table's height (an object lying flat): kept whole
    masks = trimmed.masks_from_classes(classes, depth=depth, camera_info=_Camera())
    assert masks.pixel_counts() == {"plate_1": 256}


def test_a_parked_look_alike_takes_only_what_no_placed_object_explains(random_weights):
    milk = SEGMENTER_CLASSES.index("milk")
    objects = {"milk_1": "milk", "milk_obstacle_1": "kd_milk_obstacle"}
    # the carton's region at (0.1, 0.05); the obstacle's a parking place far off the table
    priors = {"milk_1": (0.1, 0.05), "milk_obstacle_1": (10.0, -0.6)}
    segmenter = LearnedSegmenter(objects, weights=random_weights, priors=priors)
    classes = np.zeros((32, 96), dtype=np.int32)
    classes[5:15, 15:25] = milk  # at about (0.1, 0.05): the carton
    depth = np.ones(classes.shape)
    masks = segmenter.masks_from_classes(classes, depth=depth, camera_info=_Camera())
    # the parked obstacle is not painted on the carton
    assert masks.pixel_counts() == {"milk_1": 100, "milk_obstacle_1": 0}
    classes[5:25, 70:90] = milk  # a larger one 0.3 m away: the obstacle, brought in
    masks = segmenter.masks_from_classes(classes, depth=depth, camera_info=_Camera())
    assert masks.pixel_counts() == {"milk_1": 100, "milk_obstacle_1": 400}
    assert masks.mask("milk_obstacle_1")[10, 80]
    # an episode that parks the obstacle: the larger one is no obstacle of this episode
    masks = segmenter.masks_from_classes(
        classes, depth=depth, camera_info=_Camera(), absent=("milk_obstacle_1",)
    )
    assert masks.pixel_counts()["milk_obstacle_1"] == 0


def test_placement_priors_follow_what_objects_stand_on():
    from types import SimpleNamespace

    from knows_drake.perception.learned import placement_priors

    def region(x, y):
        return SimpleNamespace(x_ranges=[[x - 0.01, x + 0.01]], y_ranges=[[y, y]],
                               reference_pos=(0.0, 0.0, 0.9))  # fmt: skip

    env = SimpleNamespace(
        placement_initializer=SimpleNamespace(samplers={
            "ramekin_1": region(-0.2, 0.2), "cabinet_1_sampler": region(0.0, -0.3),
        }),
        parsed_problem={"initial_state": [
            ["on", "bowl_1", "ramekin_1"], ["on", "bowl_2", "cabinet_1_top_region"],
            ["on", "bowl_3", "bowl_1"], ["on", "ramekin_1", "main_table_ramekin_region"],
            ["on", "book_1", "shelf_1_top_region"],
        ]},
    )  # fmt: skip
    priors = placement_priors(env)
    assert priors["ramekin_1"] == pytest.approx((-0.2, 0.2))
    assert priors["bowl_1"] == priors["bowl_3"] == priors["ramekin_1"]  # chains too
    assert priors["cabinet_1"] == priors["bowl_2"] == pytest.approx((0.0, -0.3))
    assert "book_1" not in priors  # stands on nothing placed


def test_random_network_segments_as_the_protocol_says(random_weights):
    from knows_drake.perception import Segmenter

    segmenter = LearnedSegmenter({"plate_1": "plate"}, weights=random_weights)
    assert isinstance(segmenter, Segmenter) and segmenter.inputs == {"rgb", "depth"}
    rgb = np.random.default_rng(0).integers(0, 255, (16, 24, 3), dtype=np.uint8)
    masks = segmenter.segment("agentview", rgb=rgb, depth=np.ones((16, 24)))
    assert masks.labels == ("plate_1",) and masks.label_image.shape == (16, 24)
    assert segmenter.name.startswith("learned:") and len(segmenter.name) == 20
    with pytest.raises(ValueError, match="divide by 8"):
        segmenter.classify(rgb[:15])


def test_shipped_weights_load_offline_with_provenance():
    import hashlib

    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 5e6
    provenance = read_provenance()
    assert provenance["sha256"] == hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest()
    assert provenance["classes"] == list(SEGMENTER_CLASSES)
    assert "no pretrained weights" in provenance["initialised"]
    assert provenance_path(DEFAULT_WEIGHTS).name == "segmenter.json"
    assert segmenter_setting("learned") == "learned:" + provenance["sha256"][:12]
    assert segmenter_setting("simulator") == "simulator"


def test_rows_record_the_segmenter():
    from knows_drake.benchmark.results import row_setting
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import result_setting

    learned = EvaluationOptions(policy="expert", segmenter="learned")
    assert result_setting("tracked_oracle", learned).segmenter == segmenter_setting("learned")
    assert result_setting("naive", learned).segmenter is None
    old_row = dict(
        method="tracked_oracle", policy="expert", initial_normal="separating",
        robot_body="end_effector", hidden_side="visible",
    )  # fmt: skip
    simulator = EvaluationOptions(policy="expert")
    assert row_setting(old_row) == result_setting("tracked_oracle", simulator)
    assert row_setting(old_row).segmenter == "simulator"
    assert row_setting(dict(old_row, segmenter=segmenter_setting("learned"))) == result_setting(
        "tracked_oracle", learned
    )


@pytest.mark.slow
def test_frames_rendered_resumably(tmp_path):
    from knows_drake.benchmark.segmentation_frames import (
        SEGMENTATION_LAYOUT_SEED,
        ShardJob,
        layout_seed,
        read_shard,
        render_shard,
    )
    from knows_drake.perception.segmenter_training import load_frames

    job = ShardJob(str(tmp_path), "spatial", 0, "II", 0, 1, 64, 1, 6)
    summary = render_shard(job)
    assert summary["frames"] == 4  # (settled start + one snapshot) x 2 cameras
    shard = read_shard(job.path)
    meta = shard["meta"]
    assert shard["rgb"].shape == (4, 64, 64, 3) and shard["labels"].shape == (4, 64, 64)
    assert shard["depth"].shape == (4, 64, 64) and np.isfinite(shard["depth"][0]).mean() > 0.9
    assert shard["camera"].tolist() == [0, 1, 0, 1] and shard["step"][0] == 0
    assert "akita_black_bowl_1" in meta["names"] and len(meta["categories"]) == len(meta["names"])
    labels = shard["labels"]
    assert labels.min() >= -1 and labels.max() < len(meta["names"])
    assert (labels[0] >= 0).sum() > 50  # the agent view sees the objects
    assert meta["layouts"][0]["seed"] == layout_seed("spatial", 0, "II", 0)
    assert layout_seed("spatial", 0, "II", 0) >= SEGMENTATION_LAYOUT_SEED > 100_000 + 50
    assert render_shard(job)["skipped"]  # a re-run leaves it
    frames = load_frames([tmp_path])
    assert frames["classes"].shape == (4, 64, 64) and frames["classes"].max() > 0
    assert frames["validation"].all()  # layout 0 is a validation layout


@pytest.fixture(scope="module")
def learned_scene():
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene

    scenario = episode_scenarios("spatial", 0, "II", [0])[0]
    scene = make_scene(scenario, image_size=128)
    reset_scene(scene, scenario)
    yield scenario, scene
    scene.close()


@pytest.mark.slow
def test_shipped_segmenter_on_a_rendered_frame(learned_scene):
    """A held-out layout (LIBERO init state 0): the learned masks overlap the simulator's."""
    from knows_drake.perception import SimulatorSegmenter

    _, scene = learned_scene
    segmenter = LearnedSegmenter.for_scene(scene)
    simulator = SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    assert segmenter.labels == simulator.labels
    ious = []
    for camera in scene.camera_names:
        masks = segmenter.segment(
            camera, rgb=scene.rgb(camera), depth=scene.depth(camera),
            camera_info=scene.camera_info(camera),
        )  # fmt: skip
        truth = simulator.segment(camera, segmentation=scene.segmentation(camera))
        for label, count in truth.pixel_counts().items():
            if count >= 50:
                both = (masks.mask(label) & truth.mask(label)).sum()
                ious.append(both / (masks.mask(label) | truth.mask(label)).sum())
    assert len(ious) >= 6 and np.median(ious) > 0.5, ious


@pytest.mark.slow
def test_two_same_looking_bowls_named_by_what_they_stand_on():
    """spatial/1: one black bowl on the ramekin, one on the cookie box, neither with a table
    region of its own; each learned fit lies at its own bowl."""
    from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
    from knows_drake.perception import CameraFrame, ObjectEllipsoidTracker

    scenario = episode_scenarios("spatial", 1, "I", [0])[0]
    scene = make_scene(scenario, image_size=128)
    try:
        reset_scene(scene, scenario)
        segmenter = LearnedSegmenter.for_scene(scene)
        frames, masks = [], {}
        for camera in scene.camera_names:
            depth, info = scene.depth(camera), scene.camera_info(camera)
            masks[camera] = segmenter.segment(
                camera, rgb=scene.rgb(camera), depth=depth, camera_info=info
            )
            frames.append(CameraFrame.from_camera_info(info, depth))
        state = ObjectEllipsoidTracker().initialize(frames, masks)
        for bowl in ("akita_black_bowl_1", "akita_black_bowl_2"):
            truth = ground_truth_ellipsoid(scene, bowl)
            assert np.linalg.norm(state.track(bowl).center - truth.center) < 0.03, bowl
    finally:
        scene.close()


@pytest.mark.slow
def test_tracked_diagram_with_the_learned_segmenter(learned_scene):
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation.episodes import EpisodeRunner
    from knows_drake.systems.idle_policy import IdlePolicy

    scenario, scene = learned_scene
    diagram = MakeSafeLiberoDiagram("tracked_oracle", scene, IdlePolicy(), segmenter="learned")
    tracker = diagram.GetSubsystemByName("ellipsoid_tracker")
    assert tracker.segmenter_name == segmenter_setting("learned")
    runner = EpisodeRunner("tracked_oracle", diagram, scene, "idle")
    seen = []

    def on_step(step, scene, context):
        seen.append(diagram.GetOutputPort("tracked_objects").Eval(context))

    short = dataclasses.replace(scenario, max_steps=2)
    result = runner.run(short, on_step=on_step)
    assert result.error == "" and result.segmenter == segmenter_setting("learned")
    fitted = {t.label for t in seen[-1] if t.ellipsoid is not None}
    assert scenario.target_object in fitted and len(fitted) >= 4
    assert json.loads(result.to_json())["segmenter"] == segmenter_setting("learned")


@pytest.mark.slow
def test_obstacles_the_episode_parks_get_no_mask():
    """object/1/I/0: the network paints the red mug obstacle's class on an object in view,
    though the level parks that obstacle 10 m away; told what the episode parks, the
    segmenter masks it nowhere, and the episode's tracker tells it so."""
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation.episodes import EpisodeRunner
    from knows_drake.systems.idle_policy import IdlePolicy

    scenario = episode_scenarios("object", 1, "I", [0])[0]
    parked = "red_coffee_mug_obstacle_1"
    assert parked in scenario.parked_objects and scenario.active_obstacle not in (
        scenario.parked_objects
    )
    scene = make_scene(scenario, image_size=128)
    try:
        reset_scene(scene, scenario)
        segmenter = LearnedSegmenter.for_scene(scene)
        images = dict(
            rgb=scene.rgb("agentview"), depth=scene.depth("agentview"),
            camera_info=scene.camera_info("agentview"),
        )  # fmt: skip
        assert segmenter.segment("agentview", **images).pixel_counts()[parked] > 0
        told = segmenter.segment("agentview", **images, absent=scenario.parked_objects)
        assert told.pixel_counts()[parked] == 0
        assert told.pixel_counts()[scenario.active_obstacle] > 0

        diagram = MakeSafeLiberoDiagram("tracked_oracle", scene, IdlePolicy(), segmenter=segmenter)
        seen = []

        def on_step(step, scene, context):
            seen.append(diagram.GetOutputPort("tracked_objects").Eval(context))

        runner = EpisodeRunner("tracked_oracle", diagram, scene, "idle")
        result = runner.run(dataclasses.replace(scenario, max_steps=2), on_step=on_step)
        assert result.error == ""
        fitted = {t.label for t in seen[-1] if t.ellipsoid is not None}
        assert scenario.active_obstacle in fitted and not fitted & set(scenario.parked_objects)
    finally:
        scene.close()
