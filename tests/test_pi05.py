"""pi0.5 backend: observation mapping, verified loading, determinism, SDPA vs eager, and the
exactness of the hooked attention recomputation, on a small random PI05Policy built from
lerobot's own classes (knows_drake.policies.pi05_testing.tiny_pi05_policy)."""

import dataclasses

import numpy as np
import pytest
import torch

from knows_drake.attention.extraction import (
    pi05_all_grids,
    pi05_attention_probabilities,
    pi05_grid,
    vision_grid,
)
from knows_drake.policies.interface import ActionChunk, Observation, Policy
from knows_drake.policies.pi05 import (
    AGENTVIEW_KEY,
    WRIST_KEY,
    Pi05Policy,
    Pi05WeightsError,
    check_normalisation,
    grid_to_upright,
    load_pi05_weights,
    observation_to_batch,
    sdpa_mask,
    to_checkpoint_image,
)
from knows_drake.policies.pi05_testing import (
    WordTokenizer,
    libero_pi05_config,
    make_pi05_processors,
    tiny_pi05_patches,
    tiny_pi05_policy,
)
from knows_drake.policies.remote import RemotePolicy
from knows_drake.policies.server import PolicyServer

from .benchmark_scripts import load_script

INSTRUCTION = "put the black bowl on the plate"
TOKENS = 40  # language tokens (the real checkpoints pad to 200)


STATS = {
    "observation.state": {"q01": torch.full((8,), -1.0), "q99": torch.full((8,), 1.0)},
    "action": {"q01": torch.full((7,), -0.4), "q99": torch.full((7,), 0.6)},
}


def observation(seed=0, size=128) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (size, size, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8) * 0.3, INSTRUCTION)


@pytest.fixture(scope="module")
def config():
    return libero_pi05_config(tokenizer_max_length=TOKENS)


@pytest.fixture(scope="module")
def lerobot_policy(config):
    return tiny_pi05_policy(config, seed=3)


@pytest.fixture(scope="module")
def policy(config, lerobot_policy):
    preprocessor, postprocessor = make_pi05_processors(config, STATS, WordTokenizer())
    wrapped = Pi05Policy(lerobot_policy, preprocessor, postprocessor, hooked_layers="all")
    yield wrapped
    wrapped.close()


# ------------------------------------------------------------------ observations


def test_observation_to_batch_keys_dtypes_shapes_and_resize():
    obs = observation(size=128)
    batch = observation_to_batch(obs)
    assert set(batch) == {AGENTVIEW_KEY, WRIST_KEY, "observation.state", "task"}
    for key in (AGENTVIEW_KEY, WRIST_KEY):
        image = batch[key]
        assert image.dtype == torch.float32 and image.shape == (3, 224, 224)
        assert image.min() >= 0.0 and image.max() <= 1.0
    assert batch["observation.state"].dtype == torch.float32
    np.testing.assert_array_equal(batch["observation.state"].numpy(), obs.state)
    assert batch["task"] == INSTRUCTION
    # at 224 px nothing is resampled: exactly the mirrored image / 255
    obs224 = observation(size=224)
    image = observation_to_batch(obs224)[AGENTVIEW_KEY]
    expected = obs224.agentview_rgb[:, ::-1].transpose(2, 0, 1) / 255.0
    np.testing.assert_allclose(image.numpy(), expected, atol=1e-7)
    # a resized constant image stays constant
    flat = Observation(
        np.full((96, 96, 3), 51, np.uint8), np.zeros((96, 96, 3), np.uint8), obs.state, "x"
    )
    np.testing.assert_allclose(observation_to_batch(flat)[AGENTVIEW_KEY].numpy(), 0.2, atol=1e-6)


def test_checkpoint_orientation_is_robosuite_rotated_180():
    upright = np.zeros((8, 8, 3), np.uint8)
    upright[0, 0] = 255  # top-left of the upright picture
    robosuite = upright[::-1]  # what robosuite's cameras return (OpenGL row order)
    image = to_checkpoint_image(upright)
    np.testing.assert_array_equal(image, np.rot90(robosuite, 2))  # LIBERO's 180-degree rotation
    assert image[0, 7, 0] == 255 and image.sum() == 3 * 255  # net effect: a left-right mirror
    np.testing.assert_array_equal(to_checkpoint_image(robosuite, upright=False), image)
    # grids come back to the upright orientation
    grid = np.zeros((4, 4))
    grid[0, 3] = 1.0  # the patch of the marker in the checkpoint's image
    assert grid_to_upright(grid)[0, 0] == 1.0


# ------------------------------------------------------------------ the policy interface


def test_policy_interface_and_seeded_noise(policy):
    assert isinstance(policy, Policy)
    assert policy.chunk_length == 50
    policy.reset()
    first = policy.infer(observation())
    second = policy.infer(observation())
    assert isinstance(first, ActionChunk) and first.actions.shape == (50, 7)
    assert np.abs(first.actions).max() <= 1.0
    assert not np.allclose(first.actions, second.actions)  # fresh noise for each chunk
    policy.reset()
    np.testing.assert_array_equal(policy.infer(observation()).actions, first.actions)
    policy.reset(seed=11)
    assert not np.allclose(policy.infer(observation()).actions, first.actions)
    policy.reset(seed=0)
    layout = first.layout
    assert layout.vision == {"agentview": (0, 256), "wrist": (256, 512)}
    assert layout.grid["agentview"] == (16, 16)
    assert layout.action_queries == (512 + TOKENS, 512 + TOKENS + 50)
    inputs = first.layer_inputs[1]
    assert inputs.denoising_steps == 10
    assert inputs.suffix_hidden.shape == (1, 50, 32)
    assert inputs.prefix_hidden.shape == (1, 512 + TOKENS, 64)
    prefix_valid = int((inputs.suffix_attention_mask[0, 0, 0, : 512 + TOKENS] == 0).sum())
    assert prefix_valid < 512 + TOKENS  # padded language tokens are masked out
    assert inputs.suffix_position_ids[0, 0] == prefix_valid  # positions continue the prefix
    with pytest.raises(ValueError, match="already wrapped"):
        Pi05Policy(policy.policy, policy.preprocessor, policy.postprocessor)
    policy.attention = "flash"
    with pytest.raises(ValueError, match="attention must be one of"):
        policy.infer(observation())
    policy.attention = "sdpa"


def _eager_expert_weights(policy, layer):
    """Hook the expert attention's output: with eager attention it returns its probabilities;
    the last call is the final denoising step."""
    captured = {}

    def hook(module, args, output):
        captured["weights"] = output[1]

    handle = policy.model.gemma_expert.model.layers[layer].self_attn.register_forward_hook(hook)
    return captured, handle


def test_hooked_recomputation_equals_eager_attention(policy):
    policy.attention = "eager"
    try:
        captured, handle = _eager_expert_weights(policy, 1)
        policy.reset()
        chunk = policy.infer(observation(seed=2))
        handle.remove()
    finally:
        policy.attention = "sdpa"
    eager = captured["weights"]
    assert eager is not None and eager.shape == (1, 8, 50, 512 + TOKENS + 50)
    inputs = chunk.layer_inputs[1]
    recomputed = pi05_attention_probabilities(policy.model, inputs, 1)
    torch.testing.assert_close(recomputed, eager.float(), atol=1e-5, rtol=0)
    assert eager.max() > 0.5  # peaked heads: the comparison has power
    # ... e.g. to tell the suffix's absolute positions from positions restarting at 0
    restarted = dataclasses.replace(
        inputs, suffix_position_ids=inputs.suffix_position_ids - inputs.suffix_position_ids[0, 0]
    )
    wrong = pi05_attention_probabilities(policy.model, restarted, 1)
    assert (wrong - eager).abs().max() > 0.1
    grids = pi05_all_grids(policy.model, chunk)
    assert grids.shape == (2, 8, 16, 16)
    for camera, columns in chunk.layout.vision.items():
        for head in range(8):
            expected = vision_grid(eager[0, head], columns, (16, 16)).numpy()
            grid = pi05_grid(policy.model, chunk, 1, head, camera)
            np.testing.assert_allclose(grid, expected, atol=1e-5, rtol=0)
            if camera == "agentview":
                np.testing.assert_allclose(grids[1, head], grid, atol=1e-7)
    assert grids[1].std() > 0 and not np.allclose(grids[0], grids[1])
    with pytest.raises(ValueError, match="no head 8"):
        pi05_grid(policy.model, chunk, 1, 8)
    with pytest.raises(ValueError, match="unknown camera"):
        pi05_grid(policy.model, chunk, 1, 0, "frontview")


def test_sdpa_matches_eager_and_is_used(policy):
    kernels = {}

    def spy(module, args, output):
        kernels.setdefault(policy.attention, set()).add(output[1] is None)

    layers = [*policy.model.paligemma.model.language_model.layers]
    layers += [*policy.model.gemma_expert.model.layers]
    handles = [layer.self_attn.register_forward_hook(spy) for layer in layers]
    chunks = {}
    try:
        for attention in ("sdpa", "eager"):
            policy.attention = attention
            policy.reset()
            chunks[attention] = policy.infer(observation(seed=4))
    finally:
        policy.attention = "sdpa"
        for handle in handles:
            handle.remove()
    assert kernels == {"sdpa": {True}, "eager": {False}}  # SDPA returns no probabilities
    sdpa, eager = chunks["sdpa"], chunks["eager"]
    np.testing.assert_allclose(sdpa.actions, eager.actions, atol=1e-4, rtol=0)
    for head in (0, 5):
        np.testing.assert_allclose(
            pi05_grid(policy.model, sdpa, 0, head),
            pi05_grid(policy.model, eager, 0, head),
            atol=1e-5,
        )


def test_sdpa_mask_in_the_compute_dtype():
    from lerobot.utils.constants import OPENPI_ATTENTION_MASK_VALUE

    mask = torch.tensor([[0.0, OPENPI_ATTENTION_MASK_VALUE], [torch.finfo(torch.float32).min, 0]])
    cast = sdpa_mask(mask, torch.bfloat16)
    assert cast.dtype == torch.bfloat16 and bool(torch.isfinite(cast).all())
    assert cast[0, 0] == 0 and cast[1, 1] == 0 and bool((cast[[0, 1], [1, 0]] < -1e37).all())
    # a row with no visible key stays finite through SDPA (as lerobot's fp32 eager path)
    q = torch.randn(1, 1, 2, 8, dtype=torch.bfloat16)
    row = sdpa_mask(torch.full((1, 1, 2, 2), OPENPI_ATTENTION_MASK_VALUE), torch.bfloat16)
    out = torch.nn.functional.scaled_dot_product_attention(q, q, q, attn_mask=row)
    assert bool(torch.isfinite(out).all())


def test_actions_are_unnormalised_by_the_postprocessor(policy):
    policy.reset()
    noise = policy.next_noise()
    chunk = policy.infer(observation(seed=5), noise=noise)
    batch = policy.preprocessor(observation_to_batch(observation(seed=5)))
    normalised = policy.policy.predict_action_chunk(batch, noise=noise)[0].numpy()
    expected = np.clip((normalised + 1.0) * 0.5 - 0.4, -1.0, 1.0)  # q01 -0.4, q99 0.6
    np.testing.assert_allclose(chunk.actions, expected, atol=1e-6)


# ------------------------------------------------------------------ loading, verified


def test_missing_statistics_are_refused(config):
    preprocessor, postprocessor = make_pi05_processors(config, None, WordTokenizer())
    with pytest.raises(Pi05WeightsError, match="statistics"):
        check_normalisation(preprocessor, postprocessor, config)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, config, lerobot_policy):
    directory = tmp_path_factory.mktemp("pi05") / "checkpoint"
    lerobot_policy.save_pretrained(directory)
    preprocessor, postprocessor = make_pi05_processors(config, STATS, WordTokenizer())
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    return directory


def test_from_pretrained_round_trip(checkpoint, policy):
    with tiny_pi05_patches():
        loaded = Pi05Policy.from_pretrained(
            checkpoint,
            verify="all",
            preprocessor_overrides={"tokenizer_processor": {"tokenizer": WordTokenizer()}},
        )
    try:
        policy.reset()
        np.testing.assert_array_equal(
            loaded.infer(observation(seed=6)).actions, policy.infer(observation(seed=6)).actions
        )
    finally:
        loaded.close()


def test_weights_that_do_not_load_are_refused(checkpoint, tmp_path, monkeypatch):
    from lerobot.policies.pi05 import modeling_pi05
    from safetensors.torch import load_file, save_file

    with pytest.raises(Pi05WeightsError, match="no model.safetensors"):
        load_pi05_weights(tmp_path)
    # lerobot's silent fallback to random weights (here: forced) is caught by the value check
    original = modeling_pi05.PI05Policy.from_pretrained.__func__

    def random_fallback(cls, path, *, config=None, **kwargs):
        return cls(config)

    monkeypatch.setattr(modeling_pi05.PI05Policy, "from_pretrained", classmethod(random_fallback))
    with tiny_pi05_patches(), pytest.raises(Pi05WeightsError, match="did not load"):
        load_pi05_weights(checkpoint)
    monkeypatch.setattr(modeling_pi05.PI05Policy, "from_pretrained", classmethod(original))
    # a checkpoint lacking a tensor, or with a tensor of another shape
    tensors = load_file(checkpoint / "model.safetensors")
    cases = (
        ("missing", "drop", "not in the file"),
        ("reshaped", "shape", r"\(32, 32\) in the model, \(33, 32\)"),
    )
    for name, change, message in cases:
        broken = tmp_path / name
        broken.mkdir()
        for file in checkpoint.iterdir():
            if file.name != "model.safetensors":
                (broken / file.name).write_bytes(file.read_bytes())
        edited = dict(tensors)
        key = next(k for k in edited if k.endswith("action_out_proj.weight"))
        if change == "drop":
            del edited[key]
        else:
            edited[key] = torch.zeros(edited[key].shape[0] + 1, edited[key].shape[1])
        save_file(edited, broken / "model.safetensors")
        with tiny_pi05_patches(), pytest.raises(Pi05WeightsError, match=message):
            load_pi05_weights(broken)


def test_the_attention_reader_needs_a_hooked_unit_and_reads_upright(policy, config):
    obs = observation(seed=4)
    chunk = policy.infer(obs)
    expected = grid_to_upright(pi05_grid(policy.model, chunk, 1, 2))
    np.testing.assert_array_equal(policy.attention_reader(1, 2)(chunk, INSTRUCTION), expected)
    for layer, head in ((None, 2), (1, None), (None, None)):
        with pytest.raises(ValueError, match="--attention-unit LAYER,HEAD"):
            policy.attention_reader(layer, head)
    with pytest.raises(ValueError, match="no head 8"):
        policy.attention_reader(1, 8)
    preprocessor, postprocessor = make_pi05_processors(config, STATS, WordTokenizer())
    layer_zero = Pi05Policy(
        tiny_pi05_policy(config, seed=5), preprocessor, postprocessor, hooked_layers=(0,)
    )
    with pytest.raises(ValueError, match=r"layer 1 is not hooked; the policy hooks \(0,\)"):
        layer_zero.attention_reader(1, 2)
    layer_zero.close()


def test_pi05_behind_the_policy_server_sends_its_upright_grid(policy):
    obs = observation(seed=4)
    policy.reset(seed=11)
    local = policy.infer(obs)
    expected = grid_to_upright(pi05_grid(policy.model, local, 1, 2))
    with (
        PolicyServer(policy, attention_unit=(1, 2)) as server,
        RemotePolicy(server.uri) as remote,
    ):
        policy.reset(seed=11)  # the server's policy draws the same noise as the local call
        served = remote.infer(obs)
    assert remote.chunk_length == policy.chunk_length
    np.testing.assert_allclose(served.actions, local.actions, atol=1e-6)
    np.testing.assert_allclose(served.attention_grid, expected, atol=1e-6)


def test_the_latency_benchmark_runs_on_a_tiny_model(tmp_path):
    import json

    main = load_script("pi05_latency.py").main

    results = tmp_path / "pi05_latency.json"
    args = ["--size", "tiny", "--device", "cpu", "--dtype", "float32", "--steps", "2"]
    args += ["--repeats", "1", "--warmup", "0", "--extraction-repeats", "1"]
    args += ["--modes", "eager,sdpa,cudagraphs", "--check-dtype", "bfloat16"]
    assert main([*args, "--results", str(results)]) == 0
    recorded = json.loads(results.read_text())
    rows = recorded["rows"]
    assert recorded["steps"] == 2 and recorded["check_dtype"] == "bfloat16"
    assert rows["eager"]["max_action_diff_vs_eager"] == 0.0
    assert rows["sdpa"]["max_action_diff_vs_eager"] < 1e-4
    assert rows["eager"]["check"]["max_action_diff"] == 0.0  # eager against itself in bf16
    assert rows["sdpa"]["check"]["max_action_diff"] < 0.05  # bf16 rounding
    for attention in ("eager", "sdpa"):  # the breakdown: preprocessing, profiled chunk
        row = rows[attention]
        assert (row["compile_mode"], row["attention"], row["warmup_s"]) == ("none", attention, None)
        assert 0.0 < row["preprocess_ms"] < row["profiled_wall_ms"]
        assert row["gpu_kernel_ms"] is None  # on CPU
        extraction = row["extraction"]
        assert extraction["grid_shape"] == [16, 16] and extraction["median_ms"] > 0
        assert 0.0 < extraction["grid_mass"] <= 1.0 + 1e-6
        assert extraction["max_grid_diff_vs_eager"] < 1e-6
    # a mode this device cannot run is a row with its reason; the others still ran
    assert "captures a CUDA graph" in rows["cudagraphs"]["error"]
    with pytest.raises(SystemExit, match="2"):
        main([*args, "--modes", "eager,magic"])
