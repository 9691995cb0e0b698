"""The scripted expert re-entering its phase machine from states it did not reach itself.

Constructed states check the phase `ScriptedExpert.reenter` chooses (no simulation); real
LIBERO episodes check that the labeller follows the expert's own path without re-entering, and
that the expert finishes from perturbed states (knows_drake.evaluation.expert_reentry).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from knows_drake.policies.scripted_expert import (
    ExpertLabeller,
    Phase,
    ScriptedExpert,
    derive_plan,
)
from knows_drake.values import Pose

BOWL_ON_PLATE = """(define (problem p) (:domain robosuite)
  (:fixtures main_table - table)
  (:objects akita_black_bowl_1 - akita_black_bowl plate_1 - plate)
  (:goal (And (On akita_black_bowl_1 plate_1))))"""

TABLE_Z = 0.9
BOWL = np.array([0.0, 0.2, TABLE_Z])
PLATE = np.array([0.1, -0.1, TABLE_Z + 0.002])
# The bowl's rim grasp on the side facing the robot (-x): 4.5 cm out, 2.2 cm below its top.
GRASP = BOWL + [-0.045, 0.0, 0.052 - 0.022]
OPEN = [0.0393, -0.0393]  # fingers as LIBERO reads them: 7.9 cm apart
ON_THE_WALL = [0.002, -0.002]  # closed on the bowl's wall
SHUT = [0.0006, -0.0006]  # closed on nothing


def down(yaw: float = 0.0) -> np.ndarray:
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def poses(bowl=BOWL, plate=PLATE):
    return {"akita_black_bowl_1": Pose(bowl, np.eye(3)), "plate_1": Pose(plate, np.eye(3))}


@pytest.fixture(scope="module")
def expert():
    return ScriptedExpert(derive_plan(BOWL_ON_PLATE))


def entered(expert, p_WE, fingers, object_poses, **kwargs):
    state = expert.reenter(Pose(p_WE, down()), fingers, object_poses, **kwargs)
    return expert.phase(state), state


def test_far_above_with_open_fingers_is_the_approach_the_expert_starts_with(expert):
    p_WE, world = [-0.2, 0.0, 1.15], poses()
    phase, state = entered(expert, p_WE, OPEN, world)
    assert (phase, expert.step_index(state)) == (Phase.APPROACH, 0)
    fresh = expert.step(expert.initial_state(), Pose(p_WE, down()), OPEN, world)
    again = expert.step(state, Pose(p_WE, down()), OPEN, world)
    np.testing.assert_array_equal(again[0], fresh[0])  # the same action, the same grasp
    np.testing.assert_array_equal(again[1], fresh[1])


def test_above_the_grasp_descends_but_low_beside_the_bowl_retreats_first(expert):
    assert entered(expert, GRASP + [0.003, 0.0, 0.05], OPEN, poses())[0] == Phase.DESCEND
    # Beside the bowl at grasp height, not above the grasp: straight up to the hover height.
    phase, state = entered(expert, GRASP + [-0.04, 0.05, 0.0], OPEN, poses())
    assert phase == Phase.RETREAT
    _, next_state = expert.step(state, Pose(GRASP + [-0.04, 0.05, 0.0], down()), OPEN, poses())
    assert expert.phase(next_state) == Phase.RETREAT
    # ... and the same spot with the fingers shut on nothing.
    assert entered(expert, GRASP + [-0.04, 0.05, 0.0], SHUT, poses())[0] == Phase.RETREAT
    # Shut fingers far above: approach (the gripper opens on the way).
    assert entered(expert, [-0.2, 0.0, 1.15], SHUT, poses())[0] == Phase.APPROACH


def test_fingers_on_the_bowl_close_lift_carry_or_lower_by_where_it_is(expert):
    rest = {"akita_black_bowl_1": BOWL[2]}
    at_rest = entered(expert, GRASP, ON_THE_WALL, poses(), rest_z=rest)
    assert at_rest[0] == Phase.CLOSE  # on the table: tighten, then LIFT
    assert entered(expert, GRASP, ON_THE_WALL, poses())[0] == Phase.CLOSE  # no rest known
    lifted = [0.0, 0.0, 0.05]
    phase, state = entered(expert, GRASP + lifted, ON_THE_WALL, poses(BOWL + lifted), rest_z=rest)
    assert phase == Phase.LIFT  # 5 cm up, under the carry height
    p_OG, _ = expert.planned_grasp(state)
    np.testing.assert_allclose(p_OG, GRASP - BOWL, atol=1e-12)  # the grasp as observed
    high = [0.0, 0.0, 0.15]
    assert entered(expert, GRASP + high, ON_THE_WALL, poses(BOWL + high), rest_z=rest)[0] == (
        Phase.CARRY
    )
    over_plate = PLATE - BOWL + [0.0, 0.0, 0.06]
    assert (
        entered(expert, GRASP + over_plate, ON_THE_WALL, poses(BOWL + over_plate), rest_z=rest)[0]
        == Phase.LOWER
    )
    on_plate = PLATE - BOWL + [0.0, 0.0, 0.004]
    assert (
        entered(expert, GRASP + on_plate, ON_THE_WALL, poses(BOWL + on_plate), rest_z=rest)[0]
        == Phase.RELEASE
    )


def test_a_placed_bowl_is_left_alone(expert):
    on_plate = poses(bowl=PLATE + [0.0, 0.0, 0.004])
    beside = PLATE + [-0.045, 0.0, 0.04]
    phase, state = entered(expert, beside, OPEN, on_plate)
    assert (phase, expert.step_index(state)) == (Phase.RETREAT, 0)  # up from the placement
    _, done = entered(expert, [-0.2, 0.0, 1.15], OPEN, on_plate)
    assert expert.is_done(done)


def test_inconsistent_states_are_named_and_consistent_ones_are_not(expert):
    rest = {"akita_black_bowl_1": BOWL[2]}
    X_far = Pose([-0.2, 0.0, 1.15], down())
    _, approach = expert.step(expert.initial_state(), X_far, OPEN, poses())
    assert expert.inconsistency(approach, X_far, OPEN, poses(), rest_z=rest) is None
    carry = expert.reenter(
        Pose(GRASP + [0, 0, 0.15], down()), ON_THE_WALL, poses(BOWL + [0, 0, 0.15]), rest_z=rest
    )
    assert expert.phase(carry) == Phase.CARRY
    dropped = expert.inconsistency(carry, Pose(GRASP + [0, 0, 0.15], down()), OPEN, poses())
    assert dropped == "the fingers lost the object"
    holding = expert.inconsistency(
        approach, Pose(GRASP + [0, 0, 0.1], down()), ON_THE_WALL, poses(BOWL + [0, 0, 0.1])
    )
    assert holding == "the fingers hold the object"
    # The grasp is kept in the bowl's frame: pushed, it moves along; turned a quarter, the
    # point kept is no longer the side facing the robot.
    pushed = poses(bowl=BOWL + [0.1, 0.0, 0.0])
    assert expert.inconsistency(approach, X_far, OPEN, pushed) is None
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)
    turned = dict(poses(), akita_black_bowl_1=Pose(BOWL, [[c, -s, 0], [s, c, 0], [0, 0, 1]]))
    assert expert.inconsistency(approach, X_far, OPEN, turned) == "the planned grasp moved"
    placed = poses(bowl=PLATE + [0.0, 0.0, 0.004])
    assert "first undone" in expert.inconsistency(approach, X_far, OPEN, placed)
    # Low beside the bowl, whether or not the approach has planned its grasp yet.
    X_low = Pose(GRASP + [-0.04, 0.05, 0.0], down())
    for state in (approach, expert.initial_state()):
        assert (
            expert.inconsistency(state, X_low, OPEN, poses()) == "the hand is low beside an object"
        )


# ----------------------------------------------------------------------------- real LIBERO

SPATIAL = (
    "libero_spatial",
    "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
)
BBQ = ("libero_object", "pick_up_the_bbq_sauce_and_place_it_in_the_basket")


@pytest.mark.slow
def test_the_labeller_on_the_experts_own_path_never_reenters():
    from knows_drake.benchmark.init_states import load_init_states
    from knows_drake.evaluation.expert import _scene_for
    from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file

    scene = _scene_for(*BBQ)
    scene.reset(load_init_states(task_init_states_file(*BBQ))[2])
    plan = derive_plan(task_bddl_file(*BBQ))
    expert = ScriptedExpert.from_scene(plan, scene)
    labeller = ExpertLabeller(ScriptedExpert.from_scene(plan, scene))
    phases = set()
    for _ in range(300):
        observation = (scene.X_WE(), scene.gripper_qpos(), scene.object_poses())
        action = expert.act(*observation)
        np.testing.assert_array_equal(labeller.label(*observation), action)
        phases.add(labeller.labelled_phase)
        scene.step(action)
        if scene.success():
            break
    assert scene.success() and labeller.reentries == 0
    assert {Phase.APPROACH, Phase.DESCEND, Phase.CLOSE, Phase.LIFT, Phase.CARRY} <= phases


@pytest.mark.slow
@pytest.mark.parametrize(
    ("task", "layout", "kind", "entered"),
    [
        # Pushed sideways and down mid-approach: low beside the bowl, it goes up first.
        (SPATIAL, 1, "approach_offset", {Phase.RETREAT}),
        # Dropped while carried: the carry no longer fits, it grasps again.
        (BBQ, 0, "drop_carry", {Phase.APPROACH, Phase.RETREAT, Phase.DESCEND}),
        # Another episode's state with the bowl in the fingers, and no memory of it: it
        # tightens the grasp and carries on.
        (SPATIAL, 1, "mid_episode", {Phase.CLOSE}),
    ],
)
def test_the_expert_finishes_from_perturbed_states(task, layout, kind, entered):
    from knows_drake.evaluation.expert_reentry import run_perturbed_episode

    record = run_perturbed_episode(*task, layout, kind, "labeller")
    assert record["reached"]
    assert record["success"], record
    assert Phase[record["phase"]] in entered, record
