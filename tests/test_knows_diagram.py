"""The KNOWS diagram on a LIBERO episode with a small random house VLA: the wiring, what the
filter is given, and that nothing privileged leaks in."""

import numpy as np
import pytest

from tests.test_vla_policy import tiny_policy

pytestmark = pytest.mark.slow


def test_knows_filters_every_tracked_object_but_the_attended_target():
    from knows_drake.attention.target import TargetEstimatorConfig
    from knows_drake.benchmark.ground_truth import libero_filter_config
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation import EpisodeRunner
    from knows_drake.systems.vla_policy import VlaPolicy

    (scenario,) = episode_scenarios("spatial", 0, "II", episodes=(0,))
    policy, calls = tiny_policy(image_size=64, chunk=4)
    scene = make_scene(scenario, image_size=64)  # at 32 px the bowl is too small to fit
    block = VlaPolicy(policy, scenario.instruction, actions_per_chunk=2)
    diagram = MakeSafeLiberoDiagram(
        "knows",
        scene,
        block,
        read_grid=lambda chunk: _grid(policy, chunk, scenario.instruction),
        estimator_config=TargetEstimatorConfig(window=2),
        filter_config=libero_filter_config(),
    )
    runner = EpisodeRunner("knows", diagram, scene, "house")
    seen = []

    def on_step(step, scene, context):
        estimate = diagram.GetOutputPort("target_estimate").Eval(context)
        tracks = diagram.GetOutputPort("tracked_objects").Eval(context)
        obstacles = diagram.GetSubsystemByName("tracked_obstacles").GetOutputPort("obstacles")
        given = {o.name for o in obstacles.Eval(
            diagram.GetSubsystemByName("tracked_obstacles").GetMyContextFromRoot(context)
        )}  # fmt: skip
        seen.append((estimate, {t.label for t in tracks if t.ellipsoid is not None}, given))
        if step == 6:
            raise StopIteration

    result = runner.run(scenario, on_step=on_step)
    assert "StopIteration" in result.error and len(calls) == 4  # ticks 0, 2, 4, 6
    for estimate, tracked, given in seen:
        assert scenario.target_object in tracked and scenario.active_obstacle in tracked
        # the held object would also be left out; the gripper holds nothing in these steps
        assert given == tracked - {estimate.target}
    assert [e.frames for e, _, _ in seen] == [1, 2, 2, 2, 2, 2]  # a frame per inference, K = 2
    assert seen[-1][0].reason  # says why it chose or abstained

    # For benchmarks of the estimator on episodes it does not steer: spare the task objects,
    # or everything (the filter is then given no obstacle at all).
    from knows_drake.evaluation import privileged_targets

    for spare in ("task_objects", "all"):
        seen.clear()
        runner.run(scenario, on_step=on_step, spare=spare)
        spared = set(privileged_targets(scenario))
        assert seen
        for estimate, tracked, given in seen:
            assert given == (set() if spare == "all" else tracked - spared - {estimate.target})
    with pytest.raises(ValueError, match="spare"):
        runner.run(scenario, spare="target")


def _grid(policy, chunk, instruction):
    from knows_drake.attention.extraction import extract_grid

    return extract_grid(policy.model, chunk, instruction, layer=1, head=0)


def test_the_attention_reader_needs_a_selected_unit():
    from knows_drake.diagrams.safelibero import attention_reader
    from knows_drake.systems.vla_policy import VlaPolicy

    policy, _ = tiny_policy()
    block = VlaPolicy(policy, "pick up the black bowl")
    with pytest.raises(ValueError, match="no attention unit"):
        attention_reader(block)
    reader = attention_reader(block, layer=1, head=3)
    chunk = policy.infer(_observation())
    assert reader(chunk).shape == (16, 16) and 0 < reader(chunk).sum() <= 1 + 1e-6


def _observation():
    from knows_drake.policies.interface import Observation

    image = np.zeros((32, 32, 3), np.uint8)
    return Observation(image, image, np.zeros(8), "pick up the black bowl")
