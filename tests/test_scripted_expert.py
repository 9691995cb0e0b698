"""The privileged scripted expert: plans from BDDL goals, the phase machine, real LIBERO episodes.

Plan and phase-machine tests need no simulation. The simulation tests share one LIBERO scene
(building it takes about 6 s) and are marked slow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from knows_drake.benchmark.bddl import bddl_symbols
from knows_drake.policies.scripted_expert import (
    OBJECT_MODELS,
    STATE_SIZE,
    ExpertConfig,
    FixedTarget,
    Phase,
    ScriptedExpert,
    UnsupportedTaskError,
    derive_plan,
)
from knows_drake.sim.libero_setup import suite_task_names, task_bddl_file
from knows_drake.values import Pose

# ----------------------------------------------------------------------------- plans from BDDL


def plan_for(suite: str, task: str):
    return derive_plan(task_bddl_file(suite, task))


def summary(plan):
    return [
        (s.object_name, s.relation, s.destination.name, s.destination.kind, s.destination.anchor)
        for s in plan.steps
    ]


@pytest.mark.parametrize("task", suite_task_names("libero_spatial"))
def test_every_spatial_task_is_black_bowl_onto_plate(task):
    plan = plan_for("libero_spatial", task)
    assert plan.task == task
    assert summary(plan) == [("akita_black_bowl_1", "On", "plate_1", "object", "plate_1")]


@pytest.mark.parametrize("task", suite_task_names("libero_object"))
def test_every_object_task_puts_its_item_into_the_basket(task):
    (step,) = plan_for("libero_object", task).steps
    assert step.relation == "In"
    assert step.destination.name == "basket_1_contain_region"
    assert (step.destination.kind, step.destination.anchor) == ("object_region", "basket_1")
    assert step.object_name.removesuffix("_1") in task  # e.g. bbq_sauce_1 in ..._bbq_sauce_...
    assert step.object_type in OBJECT_MODELS


@pytest.mark.parametrize(
    ("task", "expected"),
    [
        ("put_the_bowl_on_the_plate", ("akita_black_bowl_1", "On", "plate_1", "object", "plate_1")),
        (
            "put_the_bowl_on_the_stove",
            (
                "akita_black_bowl_1",
                "On",
                "flat_stove_1_cook_region",
                "fixture_region",
                "flat_stove_1",
            ),
        ),
        (
            "put_the_bowl_on_top_of_the_cabinet",
            (
                "akita_black_bowl_1",
                "On",
                "wooden_cabinet_1_top_side",
                "fixture_region",
                "wooden_cabinet_1",
            ),
        ),
        (
            "put_the_cream_cheese_in_the_bowl",  # LIBERO's goal is (On cream_cheese_1 bowl)
            ("cream_cheese_1", "On", "akita_black_bowl_1", "object", "akita_black_bowl_1"),
        ),
    ],
)
def test_goal_suite_plans(task, expected):
    assert summary(plan_for("libero_goal", task)) == [expected]


def test_libero_10_two_object_plans_keep_the_goal_order():
    names = {name.split("_put")[0]: name for name in suite_task_names("libero_10")}
    basket = ("object_region", "basket_1")
    scene1 = plan_for("libero_10", names["LIVING_ROOM_SCENE1"])
    assert [(s.object_name, s.destination.kind, s.destination.anchor) for s in scene1.steps] == [
        ("alphabet_soup_1", *basket),
        ("cream_cheese_1", *basket),
    ]
    scene2 = plan_for(
        "libero_10",
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    )
    assert [s.object_name for s in scene2.steps] == ["alphabet_soup_1", "tomato_sauce_1"]
    assert summary(plan_for("libero_10", names["LIVING_ROOM_SCENE5"])) == [
        ("porcelain_mug_1", "On", "plate_1", "object", "plate_1"),
        ("white_yellow_mug_1", "On", "plate_2", "object", "plate_2"),
    ]
    assert summary(plan_for("libero_10", names["LIVING_ROOM_SCENE6"])) == [
        ("porcelain_mug_1", "On", "plate_1", "object", "plate_1"),
        (
            "chocolate_pudding_1",
            "On",
            "living_room_table_plate_right_region",
            "fixture_region",
            "living_room_table",
        ),
    ]


@pytest.mark.parametrize(
    ("suite", "task", "reason"),
    [
        ("libero_goal", "open_the_middle_drawer_of_the_cabinet", "Open"),
        ("libero_goal", "turn_on_the_stove", "Turnon"),
        ("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside", "inside a fixture"),
        ("libero_goal", "push_the_plate_to_the_front_of_the_stove", "no grasp known"),
        ("libero_10", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it", "Turnon"),
        (
            "libero_10",
            "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
            "inside a fixture",
        ),
    ],
)
def test_tasks_beyond_pick_and_place_raise_naming_the_task(suite, task, reason):
    with pytest.raises(UnsupportedTaskError, match=reason) as raised:
        plan_for(suite, task)
    assert task in str(raised.value)
    assert isinstance(raised.value, NotImplementedError)


def test_plan_from_bddl_text():
    text = """(define (problem demo) (:domain robosuite)
      (:regions (basket_region (:target floor) (:ranges ((0 0 0.1 0.1))))
                (contain_region (:target basket_1)))
      (:fixtures floor - floor)
      (:objects milk_1 - milk basket_1 - basket)  ; a comment
      (:goal (And (In milk_1 basket_1_contain_region))))"""
    symbols = bddl_symbols(text)
    assert symbols.objects == {"milk_1": "milk", "basket_1": "basket"}
    assert symbols.regions["basket_1_contain_region"] == "basket_1"
    plan = derive_plan(text, task="demo")
    assert summary(plan) == [
        ("milk_1", "In", "basket_1_contain_region", "object_region", "basket_1")
    ]


def test_fixture_destinations_need_a_world_target():
    plan = plan_for("libero_goal", "put_the_bowl_on_the_stove")
    with pytest.raises(ValueError, match="flat_stove_1_cook_region"):
        ScriptedExpert(plan)


# ----------------------------------------------------------------------------- phase machine

BOWL_ON_PLATE = """(define (problem p) (:domain robosuite)
  (:fixtures main_table - table)
  (:objects akita_black_bowl_1 - akita_black_bowl plate_1 - plate)
  (:goal (And (On akita_black_bowl_1 plate_1))))"""


def down(yaw: float) -> np.ndarray:
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class KinematicWorld:
    """A crude stand-in for LIBERO: the hand moves 60 % of each commanded delta, fingers close
    1 cm a tick, an object sticks to the closing hand if its grasp geometry fits, and falls
    onto the table (z = 0.9) or the plate when released. `refuse_grasps` closes on air."""

    TABLE_Z = 0.9

    def __init__(self, objects: dict[str, tuple[np.ndarray, float]], *, refuse_grasps=0):
        self.p_WE = np.array([-0.2, 0.0, 1.15])
        self.yaw = math.pi / 2
        self.opening = 0.078
        self.objects = {name: (np.array(p, float), yaw) for name, (p, yaw) in objects.items()}
        self.held: str | None = None
        self.offset = np.zeros(3)
        self.refuse_grasps = refuse_grasps

    def observation(self):
        poses = {n: Pose(p, rot_z(yaw)) for n, (p, yaw) in self.objects.items()}
        q = np.array([self.opening / 2, -self.opening / 2])
        return Pose(self.p_WE, down(self.yaw)), q, poses

    def grips(self, name: str) -> bool:
        p_WO, _ = self.objects[name]
        model = OBJECT_MODELS[name.rsplit("_", 1)[0]]
        top = p_WO[2] + model.hi_O[2]
        radial = np.linalg.norm(self.p_WE[:2] - p_WO[:2])
        if model.grasp.style == "rim":
            return 0.03 < radial < 0.06 and abs(self.p_WE[2] - (top - 0.022)) < 0.015
        return radial < 0.015 and top - 0.03 < self.p_WE[2] < top + 0.005

    def apply(self, action, target: str):
        action = np.asarray(action)
        assert action.shape == (7,) and np.all(np.abs(action) <= 1.0 + 1e-12)
        self.p_WE = self.p_WE + 0.6 * 0.05 * action[:3]
        self.yaw += 0.8 * 0.5 * action[5]
        if action[6] > 0:
            if self.held is None and self.opening > 0.07:
                if self.grips(target) and self.refuse_grasps == 0:
                    self.held = target
                    self.offset = self.objects[target][0] - self.p_WE
                elif self.grips(target):
                    self.refuse_grasps -= 1
            floor = 0.008 if self.held else 0.001
            self.opening = max(floor, self.opening - 0.01)
        else:
            if self.held is not None:
                p_WO, yaw = self.objects[self.held]
                plate = self.objects.get("plate_1", (np.array([9, 9, 0.0]), 0))[0]
                on_plate = np.linalg.norm(p_WO[:2] - plate[:2]) < 0.07
                self.objects[self.held] = (
                    np.array([*p_WO[:2], plate[2] + 0.004 if on_plate else self.TABLE_Z]),
                    yaw,
                )
                self.held = None
            self.opening = min(0.078, self.opening + 0.01)
        if self.held is not None:
            _, yaw = self.objects[self.held]
            self.objects[self.held] = (self.p_WE + self.offset, yaw)


def run_expert(expert, world, target, ticks=300):
    state = expert.initial_state()
    phases, attempts = [], 0
    for _ in range(ticks):
        X_WE, q, poses = world.observation()
        action, next_state = expert.step(state, X_WE, q, poses)
        phase = expert.phase(state)
        if not phases or phases[-1] != phase:
            phases.append(phase)
        attempts = max(attempts, expert.attempts(next_state))
        state = next_state
        if expert.is_done(state):
            phases.append(Phase.DONE)
            break
        world.apply(action, target)
    return state, phases, attempts


def test_phase_machine_places_the_bowl_on_the_plate():
    expert = ScriptedExpert(derive_plan(BOWL_ON_PLATE))
    world = KinematicWorld(
        {"akita_black_bowl_1": ([0.0, 0.2, 0.9], 0.3), "plate_1": ([0.1, -0.1, 0.902], 0.0)}
    )
    state, phases, attempts = run_expert(expert, world, "akita_black_bowl_1")
    assert expert.is_done(state)
    assert phases == [
        Phase.APPROACH, Phase.DESCEND, Phase.CLOSE, Phase.LIFT, Phase.CARRY, Phase.LOWER,
        Phase.RELEASE, Phase.RETREAT, Phase.DONE,
    ]  # fmt: skip
    assert attempts == 0
    p_bowl, p_plate = world.objects["akita_black_bowl_1"][0], world.objects["plate_1"][0]
    assert np.linalg.norm(p_bowl[:2] - p_plate[:2]) < 0.01  # LIBERO's On needs < 3 cm
    assert world.held is None and world.opening > 0.07


def test_a_failed_grasp_is_detected_and_retried():
    expert = ScriptedExpert(derive_plan(BOWL_ON_PLATE))
    world = KinematicWorld(
        {"akita_black_bowl_1": ([0.0, 0.2, 0.9], 0.0), "plate_1": ([0.1, -0.1, 0.902], 0.0)},
        refuse_grasps=1,
    )
    state, phases, attempts = run_expert(expert, world, "akita_black_bowl_1")
    assert attempts == 1
    assert phases[:6] == [
        Phase.APPROACH, Phase.DESCEND, Phase.CLOSE, Phase.LIFT, Phase.RETREAT, Phase.APPROACH,
    ]  # fmt: skip
    assert expert.is_done(state)
    p_bowl, p_plate = world.objects["akita_black_bowl_1"][0], world.objects["plate_1"][0]
    assert np.linalg.norm(p_bowl[:2] - p_plate[:2]) < 0.01


def test_gives_up_after_max_attempts_and_holds_still():
    expert = ScriptedExpert(derive_plan(BOWL_ON_PLATE), config=ExpertConfig(max_grasp_attempts=2))
    world = KinematicWorld(
        {"akita_black_bowl_1": ([0.0, 0.2, 0.9], 0.0), "plate_1": ([0.1, -0.1, 0.902], 0.0)},
        refuse_grasps=5,
    )
    state, _, attempts = run_expert(expert, world, "akita_black_bowl_1")
    assert expert.is_done(state) and attempts == 2
    action, _ = expert.step(state, *world.observation())
    np.testing.assert_array_equal(action, [0, 0, 0, 0, 0, 0, -1])


def test_fingers_turn_across_the_short_side_of_a_box():
    text = BOWL_ON_PLATE.replace(
        "akita_black_bowl_1 - akita_black_bowl", "cream_cheese_1 - cream_cheese"
    ).replace("(On akita_black_bowl_1", "(On cream_cheese_1")
    expert = ScriptedExpert(derive_plan(text))
    box_yaw = math.radians(30)  # long side along the box's x axis, short side along its y
    world = KinematicWorld(
        {"cream_cheese_1": ([0.05, 0.15, 0.909], box_yaw), "plate_1": ([0.1, -0.1, 0.902], 0.0)}
    )
    state = expert.initial_state()
    for _ in range(60):
        action, state = expert.step(state, *world.observation())
        if expert.phase(state) == Phase.DESCEND:
            break
        world.apply(action, "cream_cheese_1")
    assert expert.phase(state) == Phase.DESCEND
    short_axis_yaw = box_yaw + math.pi / 2
    misalignment = (world.yaw - short_axis_yaw + math.pi / 2) % math.pi - math.pi / 2
    assert abs(misalignment) < math.radians(8)


def planned_rim_side(expert, poses):
    X_WE = Pose([-0.2, 0.0, 1.15], down(math.pi / 2))
    _, state = expert.step(expert.initial_state(), X_WE, [0.039, -0.039], poses)
    p_OG, _ = expert.planned_grasp(state)
    p_WG = poses["akita_black_bowl_1"].transform(p_OG)
    u = p_WG[:2] - poses["akita_black_bowl_1"].translation[:2]
    return u / np.linalg.norm(u)


def test_rim_side_faces_the_robot_unless_the_hand_would_hit_something():
    bowl = Pose([0.0, 0.2, 0.898], np.eye(3))
    plate = Pose([0.15, -0.1, 0.902], np.eye(3))
    plan = derive_plan(BOWL_ON_PLATE.replace("plate_1 - plate", "plate_1 - plate "
                                             "wine_bottle_1 - wine_bottle"))  # fmt: skip
    far_bottle = Pose([-0.3, -0.3, 0.899], np.eye(3))
    poses = {"akita_black_bowl_1": bowl, "plate_1": plate, "wine_bottle_1": far_bottle}
    np.testing.assert_allclose(planned_rim_side(ScriptedExpert(plan), poses), [-1, 0], atol=1e-9)
    # A bottle beside the robot-facing side (as in the goal suite): the hand turns away; both
    # ways round are equally clear here.
    near_bottle = dict(poses, wine_bottle_1=Pose([-0.1, 0.2, 0.899], np.eye(3)))
    u_free = planned_rim_side(ScriptedExpert(plan), near_bottle)
    assert abs(u_free[1]) > 0.5
    # A cabinet behind the plate, where the hand will be at the release (as in the goal
    # suite): of the two, the side that keeps the hand off it at the plate.
    cabinet = (np.array([0.0, -0.33, 0.9]), np.array([0.3, -0.2, 1.13]))
    for y_sign in (1.0, -1.0):
        flipped = np.diag([1.0, y_sign, 1.0])
        boxes = {"wooden_cabinet_1": tuple(flipped @ corner for corner in cabinet)}
        mirrored = {
            name: Pose(flipped @ pose.translation, np.eye(3)) for name, pose in near_bottle.items()
        }
        mirrored["akita_black_bowl_1"] = Pose([0.0, 0.2 * y_sign, 0.898], np.eye(3))
        mirrored["wine_bottle_1"] = Pose([-0.1, 0.2 * y_sign, 0.899], np.eye(3))
        u = planned_rim_side(ScriptedExpert(plan, fixture_boxes=boxes), mirrored)
        assert u[1] * y_sign > 0.5, (y_sign, u)


def test_rectangle_box_overlap():
    from knows_drake.policies.scripted_expert import _rectangle_overlaps_box

    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    assert _rectangle_overlaps_box([1.2, 0.5], [1, 0], 0.25, 0.1, lo, hi)
    assert not _rectangle_overlaps_box([1.3, 0.5], [1, 0], 0.25, 0.1, lo, hi)
    assert not _rectangle_overlaps_box([1.3, 0.5], [0, 1], 0.25, 0.25, lo, hi)
    # Turned 45 degrees next to a corner: the box's own axes do not separate them, u does.
    s = math.sqrt(0.5)
    assert not _rectangle_overlaps_box([1.2, 1.2], [s, -s], 0.5, 0.05, lo, hi)
    assert _rectangle_overlaps_box([1.2, 1.2], [s, s], 0.5, 0.05, lo, hi)


def test_step_is_pure_and_deterministic():
    expert = ScriptedExpert(derive_plan(BOWL_ON_PLATE))
    world = KinematicWorld(
        {"akita_black_bowl_1": ([0.0, 0.2, 0.9], 0.0), "plate_1": ([0.1, -0.1, 0.902], 0.0)}
    )
    state = expert.initial_state()
    assert state.shape == (STATE_SIZE,) and np.all(np.isfinite(state))
    observation = world.observation()
    frozen = state.copy()
    first = expert.step(state, *observation)
    second = expert.step(state, *observation)
    np.testing.assert_array_equal(state, frozen)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    # 4x4 matrices are accepted as poses too (the Drake block passes them).
    X_WE, q, poses = observation
    as_matrices = {name: pose.matrix() for name, pose in poses.items()}
    np.testing.assert_allclose(expert.step(state, X_WE.matrix(), q, as_matrices)[0], first[0])


def test_fixed_target_destination_is_used():
    plan = plan_for("libero_goal", "put_the_bowl_on_the_stove")
    target = FixedTarget(p_W=(0.1, -0.1, 0.9), support_z=0.92, clear_z=0.95)
    expert = ScriptedExpert(plan, fixed_targets={"flat_stove_1_cook_region": target})
    world = KinematicWorld({"akita_black_bowl_1": ([0.0, 0.2, 0.9], 0.0)})
    world.objects["plate_1"] = (np.array([0.1, -0.1, 0.92]), 0.0)  # where the bowl lands
    state, _, _ = run_expert(expert, world, "akita_black_bowl_1")
    assert expert.is_done(state)
    assert np.linalg.norm(world.objects["akita_black_bowl_1"][0][:2] - [0.1, -0.1]) < 0.01


# ----------------------------------------------------------------------------- real LIBERO

SPATIAL_TASK = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"


@pytest.fixture(scope="module")
def spatial_scene():
    from knows_drake.sim.libero_scene import LiberoScene

    scene = LiberoScene(task_bddl_file("libero_spatial", SPATIAL_TASK), cameras=())
    yield scene
    scene.close()


@pytest.fixture(scope="module")
def spatial_init_states():
    from knows_drake.benchmark.init_states import load_init_states
    from knows_drake.sim.libero_setup import task_init_states_file

    return load_init_states(task_init_states_file("libero_spatial", SPATIAL_TASK))


@pytest.mark.slow
def test_real_episode_succeeds_on_a_spatial_task(spatial_scene, spatial_init_states):
    scene = spatial_scene
    scene.reset(spatial_init_states[0])  # SafeLIBERO protocol: seed 7, 20 settling steps
    plan = plan_for("libero_spatial", SPATIAL_TASK)
    expert = ScriptedExpert.from_scene(plan, scene)
    for _ in range(200):  # measured: succeeds after about 125 steps
        scene.step(expert.act(scene.X_WE(), scene.gripper_qpos(), scene.object_poses()))
        if scene.success():
            break
    assert scene.success(), (
        f"no success after {scene.step_count} steps, {expert.phase(expert.state)}"
    )
    assert scene.step_count < 200


@pytest.mark.slow
def test_leaf_system_matches_the_expert_in_a_diagram(spatial_scene, spatial_init_states):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from knows_drake.systems.libero_scene import LiberoSceneSystem
    from knows_drake.systems.scripted_expert import ScriptedExpertPolicy
    from knows_drake.values import CONTROL_PERIOD

    scene = spatial_scene
    plan = plan_for("libero_spatial", SPATIAL_TASK)
    builder = DiagramBuilder()
    scene_system = builder.AddSystem(LiberoSceneSystem(scene))
    policy = builder.AddSystem(ScriptedExpertPolicy(ScriptedExpert(plan)))
    for port in ("X_WE", "gripper", "object_poses"):
        builder.Connect(scene_system.GetOutputPort(port), policy.GetInputPort(port))
    builder.Connect(policy.GetOutputPort("action"), scene_system.GetInputPort("action"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    scene_system.ResetEpisode(root, spatial_init_states[1])
    policy.ResetEpisode(root)
    simulator.Initialize()

    reference = ScriptedExpert(plan)  # fed the very observations the diagram's policy sees
    scene_context = scene_system.GetMyContextFromRoot(root)
    policy_context = policy.GetMyContextFromRoot(root)
    ticks, diagram_actions = 25, []
    for k in range(ticks):
        if k > 0:  # (AdvanceTo(0) would already run the updates at t = 0)
            simulator.AdvanceTo(k * CONTROL_PERIOD)  # the updates at t_k are still to come
        X_WE = scene_system.GetOutputPort("X_WE").Eval(scene_context)
        q = scene_system.GetOutputPort("gripper").Eval(scene_context)
        poses = scene_system.GetOutputPort("object_poses").Eval(scene_context)
        np.testing.assert_array_equal(policy.phase_state(root), reference.state)
        expected = reference.act(
            X_WE.GetAsMatrix4(), q, {n: X.GetAsMatrix4() for n, X in poses.items()}
        )
        action = policy.GetOutputPort("action").Eval(policy_context)
        np.testing.assert_allclose(action, expected, atol=1e-12, err_msg=f"tick {k}")
        diagram_actions.append(action.copy())
    simulator.AdvanceTo(ticks * CONTROL_PERIOD)
    assert scene_system.SyncScene(root).step_count == ticks
    assert np.abs(np.array(diagram_actions)[:, :3]).max() > 0.5  # it did move
    p_WE_diagram = scene.X_WE().translation.copy()

    # The scene consumed exactly the actions shown, with no lag: replaying them in plain
    # Python from the same initial state lands on the same end-effector position.
    scene.reset(spatial_init_states[1])
    for action in diagram_actions:
        scene.step(action)
    np.testing.assert_allclose(scene.X_WE().translation, p_WE_diagram, atol=1e-9)
