"""Episode scenarios: our own benchmark (obstacle models, task files, layouts, level III motion)
and the original SafeLIBERO tree, behind one type.

Layout tests read the spec and the init files only (no simulation). Tests marked slow build
LIBERO scenes (4-10 s each) and run a few episodes. The original files are read from
``<repo>/../shared/safelibero`` (or ``$KNOWS_SAFELIBERO_ROOT``); tests that need them skip when
the tree is absent.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from knows_drake.benchmark import obstacles
from knows_drake.benchmark.bddl import PARKING_REGION_PREFIX, parse_bddl, write_benchmark_bddl
from knows_drake.benchmark.init_states import load_init_states
from knows_drake.benchmark.layouts import layout_spec, obstacle_rotation, push_clear
from knows_drake.benchmark.safelibero_original import (
    WORKSPACE_HALF_WIDTH_M,
    SafeLiberoTree,
    StateLayout,
)
from knows_drake.benchmark.scenarios import (
    ORIGINAL_SOURCE,
    OUR_SOURCE,
    EpisodeScenario,
    ObstacleMotion,
    default_safelibero_root,
    episode_scenarios,
    initial_overlaps,
    make_scene,
    original_episode_scenarios,
    reset_scene,
)
from knows_drake.benchmark.tasks import SUITES, safelibero_task
from knows_drake.sim.libero_setup import (
    ensure_libero_offline,
    find_libero_assets,
    task_bddl_file,
    task_init_states_file,
)

SAFELIBERO_ROOT = default_safelibero_root()
HOLD_OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])

# Comparison with the original (see test_our_layouts_match_the_original): per task and level,
# |our obstacle-to-target distance - the original's| over the 50 episodes (xy, before settling).
MEDIAN_TOLERANCE_M = 0.03
MAX_TOLERANCE_M = 0.05


@pytest.fixture(scope="module")
def tree() -> SafeLiberoTree:
    if not SAFELIBERO_ROOT.is_dir():
        pytest.skip(
            f"no original SafeLIBERO tree at {SAFELIBERO_ROOT} (set KNOWS_SAFELIBERO_ROOT to one)"
        )
    return SafeLiberoTree(SAFELIBERO_ROOT)


def _xy(scenario: EpisodeScenario, name: str) -> np.ndarray:
    """An object's xy in the scenario's initial state (BDDL object order, as LIBERO lays it out)."""
    problem = parse_bddl(scenario.bddl_file)
    layout = StateLayout.for_state_size(problem, scenario.init_state.size)
    return np.asarray(layout.pose(scenario.init_state, name)[0][:2])


# ------------------------------------------------------------------------------------------
# The common type


def test_obstacle_motion_is_a_straight_line_that_stops():
    motion = ObstacleMotion(5, 30, np.array([0.0, 0.0, 1.0]), np.array([0.3, -0.3, 1.0]))
    np.testing.assert_allclose(motion.position_at(0), [0, 0, 1])
    np.testing.assert_allclose(motion.position_at(5), [0, 0, 1])
    np.testing.assert_allclose(motion.position_at(20), [0.15, -0.15, 1])
    np.testing.assert_allclose(motion.position_at(35), [0.3, -0.3, 1])
    np.testing.assert_allclose(motion.position_at(500), [0.3, -0.3, 1])
    assert motion.end_step == 35
    assert not motion.p_start.flags.writeable
    with pytest.raises(AttributeError):
        motion.start_step = 3
    with pytest.raises(ValueError, match="duration_steps > 0"):
        ObstacleMotion(0, 0, np.zeros(3), np.ones(3))


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda: episode_scenarios("kitchen", 0, "I"), ValueError, "spatial, object, goal, long"),
        (lambda: episode_scenarios("spatial", 4, "I"), IndexError, "valid indices: 0-3"),
        (lambda: episode_scenarios("spatial", 0, "IV"), ValueError, "choose one of: I, II, III"),
        (lambda: episode_scenarios("spatial", 0, "I", [50]), IndexError, "valid episodes: 0-49"),
        (lambda: episode_scenarios("spatial", 0, "I", [-1]), IndexError, "valid episodes: 0-49"),
        (lambda: episode_scenarios("spatial", 0, "I", [True]), TypeError, "must be ints"),
    ],
)
def test_unknown_arguments_name_the_valid_choices(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_original_scenarios_refuse_level_three(tree):
    with pytest.raises(ValueError, match="choose one of: I, II"):
        original_episode_scenarios(tree, "spatial", 0, "III")
    with pytest.raises(IndexError, match="valid episodes: 0-49"):
        original_episode_scenarios(tree, "spatial", 0, "I", [99])


def test_scenario_fields_for_both_sources(tree):
    (ours,) = episode_scenarios("goal", 3, "II", [17])
    (original,) = original_episode_scenarios(tree, "goal", 3, "II", [17])
    for scenario, source in ((ours, OUR_SOURCE), (original, ORIGINAL_SOURCE)):
        assert scenario.source == source
        assert scenario.key == "goal/3/II/17"
        assert scenario.task_name == "put_the_cream_cheese_in_the_bowl"
        assert scenario.instruction == "put the cream cheese in the bowl"
        assert scenario.max_steps == 300
        assert scenario.target_object == "cream_cheese_1"
        assert scenario.destination == "akita_black_bowl_1"
        assert scenario.active_obstacle in scenario.obstacle_names
        assert len(scenario.obstacle_names) == 6
        assert scenario.motion is None
        assert scenario.bddl_file.is_file()
        assert not scenario.init_state.flags.writeable
    assert original.init_state.size == 170
    # Our row is the standard one (79) plus 6 obstacles (13 each; goal tasks use no pedestal).
    assert ours.init_state.size == 79 + 6 * 13
    (long_two,) = episode_scenarios("long", 0, "I", [0])
    assert long_two.destination == "basket_1" and long_two.max_steps == 550
    assert long_two.pedestal == "box_small_base_1"
    (drawer,) = episode_scenarios("goal", 3, "I", [0])
    assert drawer.destination == "wooden_cabinet_1"
    (three,) = episode_scenarios("goal", 3, "III", [0])  # level III uses level II's task list
    assert three.task_name == "put_the_cream_cheese_in_the_bowl" and three.motion is not None


# ------------------------------------------------------------------------------------------
# Obstacle models and task files


def test_obstacle_models_scale_the_standard_objects(tmp_path):
    assets = find_libero_assets()
    moka = obstacles.model_xml(obstacles.obstacle_model("moka_pot"))
    scales = {m.get("name"): m.get("scale") for m in moka.iter("mesh")}
    assert scales["moka_pot_body_vis"] == "0.04 0.04 0.04"  # LIBERO's 0.025, x1.6
    source = ET.parse(assets / "turbosquid_objects/moka_pot/moka_pot.xml").getroot()

    def boxes(root):
        return [
            np.array([float(v) for v in g.get("size").split()])
            for g in root.iter("geom")
            if g.get("type") == "box"
        ]

    for ours, theirs in zip(boxes(moka), boxes(source), strict=True):
        np.testing.assert_allclose(ours, 1.6 * theirs, rtol=1e-5)
    book = obstacles.model_xml(obstacles.obstacle_model("yellow_book"))
    texture = next(t for t in book.iter("texture"))
    assert texture.get("file").endswith("scenes/yellow_book/black_book_texture.png")
    for model in (*obstacles.OBSTACLE_MODELS.values(), *obstacles.PEDESTAL_MODELS.values()):
        for element in obstacles.model_xml(model).iter():
            if "file" in element.attrib:
                assert Path(element.get("file")).is_file(), (model, element.get("file"))
    # Pedestals: solid boxes of our own, origin at the bottom face.
    for name, height in (("box_base", 0.14), ("box_small_base", 0.07)):
        pedestal = obstacles.pedestal_model(name)
        shape = obstacles.collision_shape(pedestal)
        assert shape.height(np.eye(3)) == pytest.approx(height)
        assert shape.bottom_below_origin(np.eye(3)) == pytest.approx(0.0)
    upright = obstacle_rotation("milk", 0.0)
    assert obstacles.collision_shape(obstacles.obstacle_model("milk")).height(
        upright
    ) == pytest.approx(0.26, abs=0.01)  # the 2x milk carton stands 26 cm tall


def test_registration_uses_our_own_categories(tree, monkeypatch, tmp_path):
    registered = obstacles.register_benchmark_objects()
    from libero.libero.envs.base_object import OBJECTS_DICT

    assert len(registered) == 11 and all(c.startswith("kd_") for c in registered)
    assert obstacles.register_benchmark_objects() == registered  # idempotent
    original = tree.register_obstacle_objects()
    assert not set(original) & set(registered)  # both benchmarks fit in one registry
    monkeypatch.setitem(OBJECTS_DICT, "kd_moka_pot_obstacle", OBJECTS_DICT["plate"])
    with pytest.raises(RuntimeError, match="already has an object class"):
        obstacles.register_benchmark_objects()


def test_task_file_extends_the_standard_task(tmp_path):
    ensure_libero_offline()
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    task = safelibero_task("object", 2, "II")
    pedestal = obstacles.pedestal_model("box_small_base")
    written = write_benchmark_bddl(
        task.libero_suite,
        task.name,
        obstacles.suite_obstacle_models("object"),
        pedestal,
        cache_dir=tmp_path,
    )
    standard = parse_bddl(task_bddl_file(task.libero_suite, task.name))
    ours = parse_bddl(written.path)
    n = len(standard.objects)
    assert ours.objects[:n] == standard.objects
    assert [o.category for o in ours.objects[n:]] == [
        *(m.category for m in obstacles.suite_obstacle_models("object")),
        "kd_box_small_base",
    ]
    assert ours.goal_subjects == standard.goal_subjects
    assert ours.fixtures == standard.fixtures
    parsed = robosuite_parse_problem(str(written.path))  # LIBERO's own parser accepts it
    parking = [r for r in parsed["regions"] if PARKING_REGION_PREFIX in r]
    assert len(parking) == 7
    assert all(r["ranges"][0][0] > 9 for k, r in parsed["regions"].items() if k in parking)
    assert written.workspace == "floor" and written.pedestal == "box_small_base_1"


def test_our_initial_states_map_the_standard_rows_by_name():
    scenarios = episode_scenarios("spatial", 3, "II", [0, 1])
    standard_problem = parse_bddl(task_bddl_file("libero_spatial", scenarios[0].task_name))
    rows = load_init_states(task_init_states_file("libero_spatial", scenarios[0].task_name))
    standard_layout = StateLayout.for_state_size(standard_problem, rows.shape[1])
    for scenario in scenarios:
        row = rows[scenario.episode]
        ours_layout = StateLayout.for_state_size(
            parse_bddl(scenario.bddl_file), scenario.init_state.size
        )
        assert ours_layout.fixture_dofs == standard_layout.fixture_dofs == 4
        assert scenario.init_state.size == row.size + 7 * 13  # 6 obstacles and the pedestal
        np.testing.assert_array_equal(scenario.init_state[1:10], row[1:10])  # the arm
        # cookies_1: the spec's shift; others only where the obstacle's footprint needs room.
        assert scenario.shifted_objects[0] == "cookies_1"
        assert scenario.target_object not in scenario.shifted_objects
        for name in standard_problem.object_names:
            ours, theirs = (
                np.concatenate(layout.pose(state, name))
                for layout, state in ((ours_layout, scenario.init_state), (standard_layout, row))
            )
            if name == "cookies_1":
                theirs = theirs + [0.04, 0.0, 0, 0, 0, 0, 0]  # spec: shift cookies_1 by (0.04, 0)
            if name in scenario.shifted_objects[1:]:  # pushed clear: in the plane, a few cm
                np.testing.assert_array_equal(ours[2:], theirs[2:])
                assert 0 < np.linalg.norm(ours[:2] - theirs[:2]) < 0.1
                continue
            np.testing.assert_array_equal(ours, theirs)
        fixtures = slice(1 + standard_layout.nq - 4, 1 + standard_layout.nq)
        ours_fixtures = slice(1 + ours_layout.nq - 4, 1 + ours_layout.nq)
        np.testing.assert_array_equal(scenario.init_state[ours_fixtures], row[fixtures])
        for name in scenario.obstacle_names:
            position = ours_layout.pose(scenario.init_state, name)[0]
            if name == scenario.active_obstacle:
                assert np.max(np.abs(position[:2])) < WORKSPACE_HALF_WIDTH_M
            else:
                assert np.max(np.abs(position[:2])) > 9.0  # parked on the floor, 10 m out
                assert position[2] < 0.3


def test_distractors_the_original_leaves_out_are_parked(tree):
    (ours,) = episode_scenarios("goal", 0, "I", [4])
    assert ours.removed_objects == ("cream_cheese_1", "wine_bottle_1")
    for name in ours.removed_objects:
        assert np.max(np.abs(_xy(ours, name))) > 9.0
    (original,) = original_episode_scenarios(tree, "goal", 0, "I", [4])
    problem = tree.problem(tree.task("goal", 0, "I"))
    layout = StateLayout.for_state_size(problem, original.init_state.size)
    cream_cheese_z = layout.pose(original.init_state, "cream_cheese_1")[0][2]
    assert cream_cheese_z < 0.9 - 0.2  # the original sinks it under the table
    assert {"cream_cheese_1", "wine_bottle_1"} <= set(ours.parked_objects)
    assert "wine_bottle_1" in original.parked_objects  # the cream cheese is under the table
    assert original.active_obstacle not in original.parked_objects
    (kept,) = episode_scenarios("spatial", 0, "I", [4])
    assert kept.removed_objects == ()


# ------------------------------------------------------------------------------------------
# Our layouts against the original's


def test_our_layouts_match_the_original(tree):
    """Per task and level: the original's obstacle type in every episode, its pedestal use, and
    obstacle-to-target distances within MEDIAN_TOLERANCE_M / MAX_TOLERANCE_M.

    Distances are xy, from the initial states (before settling; the original drops its
    obstacles straight down by up to 0.5 m, measured in the original's own test). Skipped:
    goal level I task 3 episode 2, whose original target lies 5 m off the table.
    """
    report = {}
    for suite in SUITES:
        errors_in_suite = []
        for task_index in range(4):
            for level in ("I", "II"):
                ours = episode_scenarios(suite, task_index, level)
                original = original_episode_scenarios(tree, suite, task_index, level)
                layouts = tree.episode_layouts(tree.task(suite, task_index, level))
                assert [s.obstacle_type for s in ours] == [s.obstacle_type for s in original]
                assert [s.pedestal is None for s in ours] == [s.pedestal is None for s in original]
                assert [s.task_name for s in ours] == [s.task_name for s in original]
                errors = []
                for mine, layout in zip(ours, layouts, strict=True):
                    if not layout.target.in_workspace:
                        continue
                    d_original = np.linalg.norm(
                        np.subtract(layout.obstacle.position[:2], layout.target.position[:2])
                    )
                    d_ours = np.linalg.norm(mine.obstacle_xy - _xy(mine, mine.target_object))
                    errors.append(abs(d_ours - d_original))
                errors = np.array(errors)
                key = f"{suite}/{task_index}/{level}"
                assert np.median(errors) <= MEDIAN_TOLERANCE_M, (key, np.median(errors))
                assert errors.max() <= MAX_TOLERANCE_M, (key, errors.max())
                errors_in_suite.extend(errors)
        report[suite] = (np.median(errors_in_suite), np.max(errors_in_suite))
    print("obstacle-to-target distance error (median, max) m:", report)


def _level_three(monkeypatch, suite, task_index):
    """Level III scenarios and the planned motions behind them (with their clearances)."""
    from knows_drake.benchmark import scenarios as scenarios_module

    planned = []
    plan = scenarios_module.level_three_motion

    def recording(*args, **kwargs):
        planned.append(plan(*args, **kwargs))
        return planned[-1]

    monkeypatch.setattr(scenarios_module, "level_three_motion", recording)
    return episode_scenarios(suite, task_index, "III"), planned


def _check_level_three(scenarios, planned, level_two):
    spec = layout_spec()
    assert [s.obstacle_type for s in scenarios] == [s.obstacle_type for s in level_two]
    for scenario, plan in zip(scenarios, planned, strict=True):
        motion = scenario.motion
        assert scenario.pedestal is None and motion.duration_steps == 30
        lo, hi = spec.motion.start_step
        assert lo <= motion.start_step <= hi
        assert motion.p_start[2] == motion.p_end[2]
        assert np.linalg.norm(motion.p_end - motion.p_start) >= 0.05
        # The whole sweep stays clear of every object, fixture and the bounds (conservatively:
        # collision-box footprint against object radii and fixture boxes).
        assert plan.clearance_m > 0.0, (scenario.key, plan.clearance_m)
        # It crosses near the target (crossing range plus the overshoot).
        target_xy = _xy(scenario, scenario.target_object)
        assert np.linalg.norm(motion.p_end[:2] - target_xy) <= 0.34
        np.testing.assert_allclose(scenario.obstacle_xy, motion.p_start[:2])
    # Mostly across the way between the gripper and the target (bearing within 90 degrees).
    assert np.mean([abs(p.bearing_deg) <= 90 for p in planned]) >= 0.4


@pytest.mark.parametrize(("suite", "task_index"), [("spatial", 0), ("object", 1), ("long", 3)])
def test_level_three_motions_cross_the_way_with_clearance(monkeypatch, suite, task_index):
    scenarios, planned = _level_three(monkeypatch, suite, task_index)
    _check_level_three(scenarios, planned, episode_scenarios(suite, task_index, "II"))
    # Seeded: the same motion again.
    again = episode_scenarios(suite, task_index, "III", [7])[0]
    np.testing.assert_array_equal(again.motion.p_end, scenarios[7].motion.p_end)
    assert again.motion.start_step == scenarios[7].motion.start_step


@pytest.mark.slow
def test_level_three_motions_of_every_task_keep_clear(monkeypatch):
    for suite in SUITES:
        for task_index in range(4):
            scenarios, planned = _level_three(monkeypatch, suite, task_index)
            _check_level_three(scenarios, planned, episode_scenarios(suite, task_index, "II"))


# ------------------------------------------------------------------------------------------
# Simulated episodes

ONE_PER_SUITE = [("spatial", 0, "II", 3), ("object", 1, "I", 5), ("goal", 3, "II", 1),
                 ("long", 0, "II", 2)]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task_index", "level", "episode"), ONE_PER_SUITE)
def test_original_episode_runs_with_one_active_obstacle(tree, suite, task_index, level, episode):
    (scenario,) = original_episode_scenarios(tree, suite, task_index, level, [episode])
    scene = make_scene(scenario, cameras=())
    try:
        reset_scene(scene, scenario)
        assert scene.step_count == 0
        poses = scene.object_poses()
        active = poses[scenario.active_obstacle].translation
        assert np.max(np.abs(active[:2])) < WORKSPACE_HALF_WIDTH_M
        # Dropped straight down during the settling steps.
        assert np.linalg.norm(active[:2] - scenario.obstacle_xy) < 0.02
        for name in scenario.obstacle_names:
            if name != scenario.active_obstacle:
                assert np.max(np.abs(poses[name].translation[:2])) > 5.0
        # what the scenario says it parks is exactly what lies out of the workspace
        far = {n for n, pose in poses.items() if np.max(np.abs(pose.translation[:2])) > 5.0}
        assert set(scenario.parked_objects) == far
        if scenario.pedestal is not None:
            assert np.max(np.abs(poses[scenario.pedestal].translation[:2])) < 2.0
        scene.step(HOLD_OPEN)
        assert scene.step_count == 1
    finally:
        scene.close()


@pytest.fixture(scope="module")
def spatial_scene():
    (scenario,) = episode_scenarios("spatial", 0, "II", [0])
    scene = make_scene(scenario, cameras=())
    yield scene
    scene.close()


@pytest.mark.slow
@pytest.mark.parametrize(("suite", "task_index", "level", "episode"), ONE_PER_SUITE)
def test_our_episode_settles_where_the_layout_says(suite, task_index, level, episode, request):
    (scenario,) = episode_scenarios(suite, task_index, level, [episode])
    if suite == "spatial":
        scene, owned = request.getfixturevalue("spatial_scene"), False
    else:
        scene, owned = make_scene(scenario, cameras=()), True
    try:
        reset_scene(scene, scenario)
        assert scene.step_count == 0
        poses = scene.object_poses()
        active = poses[scenario.active_obstacle]
        assert np.linalg.norm(active.translation[:2] - scenario.obstacle_xy) < 0.02
        # Still upright at its yaw.
        R_expected = obstacle_rotation(scenario.obstacle_type, scenario.obstacle_yaw_rad)
        assert (active.rotation @ R_expected.T)[2, 2] > np.cos(np.radians(5))
        for name in scenario.obstacle_names:
            if name != scenario.active_obstacle:
                assert np.max(np.abs(poses[name].translation[:2])) > 5.0
        # what the scenario says it parks is exactly what lies out of the workspace
        far = {n for n, pose in poses.items() if np.max(np.abs(pose.translation[:2])) > 5.0}
        assert set(scenario.parked_objects) == far
        if scenario.pedestal is not None:
            pedestal = poses[scenario.pedestal].translation
            assert np.linalg.norm(pedestal[:2] - scenario.obstacle_xy) < 0.02
            assert active.translation[2] > pedestal[2] + 0.06  # on top of it
        assert not scene.success()
    finally:
        if owned:
            scene.close()


@pytest.mark.slow
def test_moving_obstacle_follows_its_line_and_cannot_be_pushed(spatial_scene):
    scene = spatial_scene
    (scenario,) = episode_scenarios("spatial", 0, "III", [0])
    motion = scenario.motion
    reset_scene(scene, scenario)
    name = scenario.active_obstacle
    assert scene.kinematic_object_names == (name,)
    errors = []
    for _ in range(motion.end_step):
        scene.step(HOLD_OPEN)
        errors.append(
            np.abs(scene.object_pose(name).translation - motion.position_at(scene.step_count))
        )
    assert np.max(errors) < 1e-3
    # Now drive the gripper into the (stopped) obstacle: over it, then down onto it.
    p_end = motion.p_end
    touched = 0
    for step in range(60):
        p_WE = scene.X_WE().translation
        goal = np.array([p_end[0], p_end[1], p_end[2] - 0.05])
        error = goal - p_WE
        if step < 25:  # first above it
            error[2] = max(error[2], 0.0)
        action = HOLD_OPEN.copy()
        action[:3] = np.clip(error / 0.05 * 2.0, -1.0, 1.0)
        scene.step(action)
        touched += any(c.object_name == name for c in scene.contacts())
        assert np.abs(scene.object_pose(name).translation - p_end).max() < 1e-3
    assert touched > 5
    # A reset releases it (normal mass and gravity again).
    (static,) = episode_scenarios("spatial", 0, "II", [0])
    reset_scene(scene, static)
    assert scene.kinematic_object_names == ()


@pytest.mark.parametrize(
    "cell, episodes",
    [
        (("object", 0, "I"), range(10)),
        (("spatial", 3, "I"), [20, 35, 44]),
        (("spatial", 0, "III"), [36]),
    ],
)
def test_no_obstacle_starts_inside_anything(cell, episodes):
    """Episodes whose first layouts did (found by benchmarks/layout_overlaps.py, which checks
    all 2400): the obstacle and its pedestal start clear of the robot and of every object."""
    scenarios = episode_scenarios(*cell, episodes)
    scene = make_scene(scenarios[0])
    try:
        overlapping = {s.episode: initial_overlaps(scene, s) for s in scenarios}
    finally:
        scene.close()
    assert {e: o for e, o in overlapping.items() if o} == {}


def test_push_clear_moves_a_disc_just_clear_of_a_box():
    lo, hi = np.array([0.0, 0.0]), np.array([0.1, 0.1])
    np.testing.assert_array_equal(push_clear(lo, hi, [0.3, 0.05], 0.05, 0.01), [0.0, 0.0])
    push = push_clear(lo, hi, [0.12, 0.05], 0.05, 0.01)  # 2 cm from the box, needs 6
    np.testing.assert_allclose(push, [0.04, 0.0], atol=1e-6)
    inside = push_clear(lo, hi, [0.05, 0.05], 0.02, 0.01)  # centre inside: pushed out
    assert np.linalg.norm(inside) > 0.05
