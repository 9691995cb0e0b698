"""The house VLA's model, checkpoints, policy interface and attention capture (tiny configs)."""

import dataclasses

import numpy as np
import pytest
import torch

from knows_drake.policies.house_vla import (
    HouseVla,
    HouseVlaConfig,
    HouseVlaPolicy,
    build_vocabulary,
    load_checkpoint,
    save_checkpoint,
)
from knows_drake.policies.interface import ActionChunk, Observation, Policy

INSTRUCTIONS = ("put the bowl on the plate", "pick up the milk and place it in the basket")


def tiny_config(**changes) -> HouseVlaConfig:
    fields = dict(
        image_size=32, agentview_patch=8, wrist_patch=16, width=32, layers=2, heads=4,
        kv_heads=2, chunk=4, max_words=12, vocabulary=build_vocabulary(INSTRUCTIONS),
    )  # fmt: skip
    return HouseVlaConfig(**{**fields, **changes})


def observation(seed=0, instruction=INSTRUCTIONS[0]) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8), instruction)


def test_inference_is_deterministic_and_bounded():
    torch.manual_seed(0)
    policy = HouseVlaPolicy(HouseVla(tiny_config()))
    assert isinstance(policy, Policy)
    first, second = policy.infer(observation()), policy.infer(observation())
    assert isinstance(first, ActionChunk) and first.actions.shape == (4, 7)
    np.testing.assert_array_equal(first.actions, second.actions)
    assert np.abs(first.actions).max() <= 1.0
    other = policy.infer(observation(instruction=INSTRUCTIONS[1]))
    assert not np.allclose(other.actions, first.actions)  # the instruction matters
    unknown = policy.model.tokenize(["put the teapot on the plate"])[0]
    assert unknown[2].item() == 1  # "teapot" -> <unk>


def test_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(1)
    model = HouseVla(tiny_config())
    save_checkpoint(model, tmp_path / "ckpt", dataset="abc123", command="python -m x")
    loaded, metadata = load_checkpoint(tmp_path / "ckpt", expected=tiny_config())
    assert metadata == {"dataset": "abc123", "command": "python -m x"}
    np.testing.assert_array_equal(
        HouseVlaPolicy(model).infer(observation()).actions,
        HouseVlaPolicy(loaded).infer(observation()).actions,
    )
    with pytest.raises(ValueError, match="different config.*width"):
        load_checkpoint(tmp_path / "ckpt", expected=tiny_config(width=64))
    save_checkpoint(HouseVla(tiny_config(width=64)), tmp_path / "wide")
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(
        (tmp_path / "wide" / "model.safetensors").read_bytes()
    )
    with pytest.raises(ValueError, match="does not match its config"):
        load_checkpoint(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="not a house-VLA checkpoint"):
        load_checkpoint(tmp_path / "nothing")


def test_a_few_training_steps_reduce_the_loss():
    torch.manual_seed(2)
    model = HouseVla(tiny_config()).train()
    batch = [observation(seed, INSTRUCTIONS[seed % 2]) for seed in range(16)]
    images = lambda key: torch.stack(  # noqa: E731
        [torch.as_tensor(getattr(o, key)).permute(2, 0, 1) / 255.0 for o in batch]
    )
    words = model.tokenize([o.instruction for o in batch])
    states = torch.stack([torch.as_tensor(o.state) for o in batch])
    # Targets that depend on the instruction and the state, as demonstrations would.
    target = torch.tanh(states[:, None, :7].expand(-1, 4, -1) + (words[:, :1, None] == 2) * 0.5)
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = torch.nn.functional.l1_loss(
            model(images("agentview_rgb"), images("wrist_rgb"), words, states), target
        )
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_hooked_layer_inputs_recompute_the_fused_attention_exactly():
    """From a captured layer input, softmax(QK^T / sqrt(d)) with RoPE at absolute positions and
    the grouped KV heads expanded reproduces what the fused kernel computed."""
    torch.manual_seed(3)
    policy = HouseVlaPolicy(HouseVla(tiny_config()), hooked_layers=[1])
    chunk = policy.infer(observation())
    x = chunk.layer_inputs[1]
    layer = policy.model.layers[1]
    normed = layer.input_norm(x)
    positions = torch.arange(x.shape[1])
    q, k = layer.attention.queries_keys(normed, positions)
    groups = layer.attention.config.heads // layer.attention.config.kv_heads
    k = k.repeat_interleave(groups, 1)
    words = policy.model.tokenize([INSTRUCTIONS[0]])
    mask = policy.model.attention_mask(words)
    scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
    probabilities = scores.masked_fill(~mask, float("-inf")).softmax(-1)
    v = layer.attention.v_proj(normed).view(1, x.shape[1], -1, q.shape[-1]).transpose(1, 2)
    manual = probabilities @ v.repeat_interleave(groups, 1)
    manual = layer.attention.o_proj(manual.transpose(1, 2).reshape(1, x.shape[1], -1))
    fused = layer.attention(normed, positions, mask)
    torch.testing.assert_close(manual, fused, atol=1e-5, rtol=1e-5)
    start, stop = chunk.layout.action_queries
    vision_start, vision_stop = chunk.layout.vision["agentview"]
    head = probabilities[0, 2, start:stop, vision_start:vision_stop]  # one head's A x V block
    assert head.shape == (4, 16) and torch.all(head >= 0)


def test_bad_observations_are_refused():
    good = observation()
    with pytest.raises(ValueError, match="uint8"):
        dataclasses.replace(good, agentview_rgb=good.agentview_rgb.astype(float))
    with pytest.raises(ValueError, match="state"):
        dataclasses.replace(good, state=np.full(8, np.nan))
    policy = HouseVlaPolicy(HouseVla(tiny_config()))
    wrong_size = dataclasses.replace(good, agentview_rgb=np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="32 x 32"):
        policy.infer(wrong_size)
    with pytest.raises(ValueError, match="no layer"):
        HouseVlaPolicy(HouseVla(tiny_config()), hooked_layers=[5])


def test_the_shipped_checkpoint_loads_with_its_provenance():
    import dataclasses

    from knows_drake.policies.house_vla import (
        SHIPPED_CHECKPOINT,
        HouseVlaConfig,
        load_checkpoint,
        load_house_policy,
    )

    policy = load_house_policy(hooked_layers="all")
    config = policy.model.config
    assert (config.image_size, config.chunk, policy.chunk_length) == (128, 8, 8)
    assert sum(p.numel() for p in policy.model.parameters()) < 30e6 / 4  # fp32 under 30 MB
    metadata = policy.metadata
    assert len(metadata["dataset_fingerprint"]) == 64 and metadata["dataset_episodes"] > 0
    assert metadata["command"].startswith("python -m knows_drake.train")
    other = HouseVlaConfig(**{**dataclasses.asdict(config), "width": config.width * 2})
    with pytest.raises(ValueError, match="different config"):
        load_checkpoint(SHIPPED_CHECKPOINT, expected=other)


def test_rotation_6d_state_features_are_continuous_where_axis_angle_flips():
    from scipy.spatial.transform import Rotation

    from knows_drake.policies.house_vla import axis_angle_to_matrix, encode_state

    rotvecs = torch.tensor(
        np.r_[np.random.default_rng(0).normal(size=(20, 3)), [[0.0, 0.0, 0.0], [1e-8, 0, 0]]]
    )
    np.testing.assert_allclose(
        axis_angle_to_matrix(rotvecs).numpy(), Rotation.from_rotvec(rotvecs.numpy()).as_matrix(),
        atol=1e-12,
    )  # fmt: skip
    # A gripper pointing down (a half turn about a horizontal axis), rolled a little about
    # that axis: the axis-angle vector of LIBERO's state jumps to its antipode where the angle
    # passes pi (as seen in a filtered episode), the rotation matrix does not.
    axis = np.array([0.6, 0.8, 0.0])
    before, after = (Rotation.from_rotvec((np.pi + t) * axis) for t in (-0.01, 0.01))
    states = torch.zeros(2, 8, dtype=torch.float64)
    states[0, 3:6] = torch.tensor(before.as_rotvec())
    states[1, 3:6] = torch.tensor(after.as_rotvec())
    assert (states[0, 3:6] - states[1, 3:6]).norm() > 5.0  # the flip
    features = encode_state(states, "rotation_6d")
    assert features.shape == (2, 11)
    assert (features[0] - features[1]).norm() < 0.05
    assert torch.equal(encode_state(states, "axis_angle"), states)
    model = HouseVla(tiny_config(state_encoding="rotation_6d"))
    assert model.state_projection.in_features == 11
    with pytest.raises(ValueError, match="state_encoding"):
        tiny_config(state_encoding="quaternion")


def test_a_warm_start_copies_the_weights_and_drops_only_the_axis_angle_columns(tmp_path):
    from knows_drake.policies.house_vla import warm_start

    torch.manual_seed(2)
    source = HouseVla(tiny_config())
    save_checkpoint(source, tmp_path / "source")
    # The same words in another order, one new word: rows follow the words, not the indices.
    vocabulary = source.config.vocabulary[:2] + source.config.vocabulary[2:][::-1] + ["teapot"]
    target = HouseVla(tiny_config(state_encoding="rotation_6d", vocabulary=vocabulary))
    fresh_teapot = target.word_embedding.weight[-1].clone()
    adapted = warm_start(target, tmp_path / "source")
    assert adapted == ["word_embedding.weight", "state_projection.weight"]
    assert torch.equal(
        target.layers[1].attention.q_proj.weight, source.layers[1].attention.q_proj.weight
    )
    for word in source.config.vocabulary:
        assert torch.equal(
            target.word_embedding.weight[vocabulary.index(word)],
            source.word_embedding.weight[source.config.vocabulary.index(word)],
        )
    assert torch.equal(target.word_embedding.weight[-1], fresh_teapot)
    # The warm-started model acts as the source would with its orientation inputs cut.
    with torch.no_grad():
        source.state_projection.weight[:, 3:6] = 0.0
    obs = observation(3)
    np.testing.assert_allclose(
        HouseVlaPolicy(target).infer(obs).actions, HouseVlaPolicy(source).infer(obs).actions,
        atol=1e-6,
    )  # fmt: skip
    with pytest.raises(ValueError, match="architecture differs in.*width"):
        warm_start(HouseVla(tiny_config(width=64)), tmp_path / "source")
    save_checkpoint(target, tmp_path / "six")
    with pytest.raises(ValueError, match="rotation_6d"):
        warm_start(HouseVla(tiny_config()), tmp_path / "six")


def test_the_shipped_checkpoint_is_the_six_task_retrain_and_knows_can_read_it():
    """The shipped checkpoint is the six-task retrain (RESULTS.md, "The six-task retrain"); the
    models shipped before it stay loadable from benchmarks/results for their recorded rows."""
    from pathlib import Path

    from knows_drake.benchmark.results import LEGACY_HOUSE_WEIGHTS
    from knows_drake.policies.loading import house_attention_unit, load_vla, policy_weights

    assert policy_weights("house") == "876d0750b632"
    table1 = Path(__file__).parents[1] / "benchmarks/results/house_vla/dart05_h200/policy"
    assert policy_weights(str(table1)) == "3b3d1211b154"  # the model of Table 1 (RESULTS.md)
    previous = Path(__file__).parents[1] / "benchmarks/results/house_vla/clean219"
    assert policy_weights(str(previous)) == LEGACY_HOUSE_WEIGHTS
    assert load_vla(str(previous)).model.config.state_encoding == "axis_angle"
    policy = load_vla("house", hooked_layers=(1,))
    assert policy.model.config.state_encoding == "rotation_6d"
    assert house_attention_unit("house") == (1, 2)
    assert policy.metadata["dataset_episodes"] == 266  # the four tasks' 176 + two more tasks' 90
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
    state = np.array([-0.2, 0.0, 1.1, 3.1, 0.1, 0.0, 0.04, -0.04])
    instruction = "pick up the bbq sauce and place it in the basket"
    first, again = (policy.infer(Observation(image, image, state, instruction)) for _ in "ab")
    assert first.actions.shape == (8, 7) and np.all(np.isfinite(first.actions))
    np.testing.assert_array_equal(first.actions, again.actions)
