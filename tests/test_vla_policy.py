"""The house VLA as a Drake block (VlaPolicy) and in receding horizon (ChunkExecutor)."""

import numpy as np
import pytest
import torch

from knows_drake.policies.chunking import (
    ChunkExecutor,
    TemporalEnsembleExecutor,
    proprio_state,
)
from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.interface import Observation

INSTRUCTION = "pick up the black bowl and place it on the plate"


def tiny_policy(image_size=32, chunk=4, seed=0):
    torch.manual_seed(seed)
    config = HouseVlaConfig.for_image_size(
        image_size, width=32, layers=2, heads=4, kv_heads=2, chunk=chunk,
        vocabulary=["<pad>", "<unk>", *INSTRUCTION.split()],
    )  # fmt: skip
    model = HouseVla(config)
    with torch.no_grad():  # large action-head weights: actions differ visibly between frames
        model.action_head.weight.mul_(5.0)
    policy = HouseVlaPolicy(model, hooked_layers=(1,))
    calls = []
    model.register_forward_hook(lambda *_: calls.append(1))
    return policy, calls


def observation(seed, size=32):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return Observation(image, image, rng.normal(size=8), INSTRUCTION)


def test_the_executor_runs_n_actions_of_each_chunk_then_infers_again():
    policy, calls = tiny_policy(chunk=4)
    executor = ChunkExecutor(policy, actions_per_chunk=3)
    first = policy.infer(observation(0)).actions
    calls.clear()
    taken = [executor.act(observation(0 if i < 3 else i)) for i in range(7)]
    assert len(calls) == executor.inferences == 3  # steps 0, 3 and 6
    assert [fresh is not None for _, fresh in taken] == [1, 0, 0, 1, 0, 0, 1]
    np.testing.assert_array_equal(np.array([a for a, _ in taken[:3]]), first[:3])
    fourth = policy.infer(observation(3)).actions[0]  # the fourth action starts a new chunk
    np.testing.assert_array_equal(taken[3][0], fourth)
    assert not np.allclose(fourth, first[3], atol=1e-3)
    assert 1 in taken[0][1].layer_inputs  # the hooked layer's input rides along
    executor.reset()
    assert executor.act(observation(9))[1] is not None


def test_the_temporal_ensemble_averages_every_live_chunks_prediction_for_the_step():
    policy, calls = tiny_policy(chunk=4)
    decay = 0.5
    executor = TemporalEnsembleExecutor(policy, decay=decay)
    chunks = [policy.infer(observation(i)).actions.astype(float) for i in range(6)]
    calls.clear()
    taken = [executor.act(observation(i))[0] for i in range(6)]
    assert len(calls) == executor.inferences == 6  # a chunk at every step
    np.testing.assert_allclose(taken[0][:-1], chunks[0][0][:-1], rtol=1e-6)
    # Step 5: chunks 2..5 are live (H = 4), predicting it at indices 3, 2, 1, 0.
    live = np.stack([chunks[2][3], chunks[3][2], chunks[4][1], chunks[5][0]])
    weights = np.exp(-decay * np.arange(4))  # the oldest weighted most
    expected = weights @ live / weights.sum()
    np.testing.assert_allclose(taken[5][:-1], expected[:-1], rtol=1e-5, atol=1e-7)
    assert taken[5][-1] == np.sign(expected[-1])  # the gripper: open or closed, not between
    with pytest.raises(ValueError, match="decay"):
        TemporalEnsembleExecutor(policy, decay=-1.0)


def test_actions_per_chunk_must_fit_the_chunk():
    policy, _ = tiny_policy(chunk=4)
    for bad in (0, 5):
        with pytest.raises(ValueError, match="actions_per_chunk must lie in 1..4"):
            ChunkExecutor(policy, bad)


def test_proprio_state_is_position_axis_angle_and_fingers():
    X = np.eye(4)
    X[:3, 3] = [0.1, -0.2, 0.9]
    X[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    state = proprio_state(X, [0.04, -0.04])
    np.testing.assert_allclose(state, [0.1, -0.2, 0.9, 0, 0, np.pi / 2, 0.04, -0.04], atol=1e-6)


@pytest.mark.slow
def test_the_drake_block_drives_libero_as_the_executor_does():
    """VlaPolicy in a No-CBF diagram and a plain ChunkExecutor loop on a second scene of the same
    episode: the same actions, hence the same end-effector path; one inference per 3 ticks."""
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation import EpisodeRunner
    from knows_drake.policies.demos import scene_observation
    from knows_drake.systems.vla_policy import VlaPolicy

    (scenario,) = episode_scenarios("spatial", 0, "I", episodes=(0,))
    steps = 7
    policy, calls = tiny_policy(chunk=4)
    scene = make_scene(scenario, image_size=32)
    block = VlaPolicy(policy, scenario.instruction, actions_per_chunk=3)
    runner = EpisodeRunner("no_cbf", MakeSafeLiberoDiagram("no_cbf", scene, block), scene, "house")
    path, fresh = [], []

    def on_step(step, scene, context):
        path.append(scene.X_WE().translation.copy())
        port = runner.diagram.GetSubsystemByName("policy").GetOutputPort("policy_step")
        fresh.append(port.Eval(block.GetMyContextFromRoot(context)).chunk is not None)
        if step == steps:
            raise StopIteration  # ends the episode early (recorded as errored)

    result = runner.run(scenario, on_step=on_step)
    assert "StopIteration" in result.error
    assert len(calls) == 3  # ticks 0, 3, 6
    assert fresh[:6] == [False, False, True, False, False, True]  # ticks 1..6
    reference_scene = make_scene(scenario, image_size=32)
    reset_scene(reference_scene, scenario)
    executor = ChunkExecutor(policy, actions_per_chunk=3)
    expected = []
    for _ in range(steps):
        action, _ = executor.act(scene_observation(reference_scene, scenario.instruction))
        reference_scene.step(action)
        expected.append(reference_scene.X_WE().translation.copy())
    np.testing.assert_allclose(np.array(path), np.array(expected), atol=1e-9)
    assert np.linalg.norm(expected[-1] - expected[0]) > 1e-3  # the arm moved


def test_the_block_refuses_an_empty_instruction():
    from knows_drake.systems.vla_policy import VlaPolicy

    policy, _ = tiny_policy()
    with pytest.raises(ValueError, match="instruction is empty"):
        VlaPolicy(policy, "  ")
