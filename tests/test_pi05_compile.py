"""pi0.5's compiled inference path (knows_drake.policies.pi05_compiled) on a small random
PI05Policy: the static chunk function is lerobot's sample_actions bit for bit, its compiled form
(torch.compile mode "default", the one that runs on a CPU) gives the eager path's actions and
attention grid, and a call that would need another capture is refused."""

import numpy as np
import pytest
import torch

from knows_drake.attention.extraction import pi05_grid
from knows_drake.policies.interface import Observation
from knows_drake.policies.pi05 import Pi05CompileError, Pi05Policy, observation_to_batch
from knows_drake.policies.pi05_compiled import CompiledChunk, CompiledGrid
from knows_drake.policies.pi05_testing import (
    WordTokenizer,
    libero_pi05_config,
    make_pi05_processors,
    tiny_pi05_policy,
)

INSTRUCTION = "put the black bowl on the plate"
TOKENS = 40
STATS = {
    "observation.state": {"q01": torch.full((8,), -1.0), "q99": torch.full((8,), 1.0)},
    "action": {"q01": torch.full((7,), -0.4), "q99": torch.full((7,), 0.6)},
}
FIELDS = (
    "prefix_hidden",
    "prefix_position_ids",
    "prefix_attention_mask",
    "suffix_hidden",
    "suffix_position_ids",
    "suffix_attention_mask",
)


def observation(seed=0, size=128, instruction=INSTRUCTION) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (size, size, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8) * 0.3, instruction)


def wrap(config, seed=3, **options) -> Pi05Policy:
    preprocessor, postprocessor = make_pi05_processors(config, STATS, WordTokenizer())
    return Pi05Policy(tiny_pi05_policy(config, seed=seed), preprocessor, postprocessor, **options)


# ------------------------------------------------------------------ the static function


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_static_chunk_is_lerobots_sample_actions_bit_for_bit(dtype):
    config = libero_pi05_config(tokenizer_max_length=TOKENS, dtype=dtype)
    policy = wrap(config, hooked_layers="all")
    try:
        obs = observation(seed=2)
        batch = policy.preprocessor(observation_to_batch(obs))
        for attention in ("eager", "sdpa"):
            policy.attention = attention
            noise = policy.next_noise()
            eager = policy.infer(obs, noise=noise)  # lerobot's path, inputs hooked
            expected = policy.policy.predict_action_chunk(batch, noise=noise)
            static = CompiledChunk(
                policy.policy, mode="uncompiled", hooked_layers=(0, 1), attention=attention
            )
            static.warm_up(batch, noise)
            actions, layer_inputs = static(batch, noise)
            torch.testing.assert_close(actions, expected, atol=0, rtol=0)
            for layer in (0, 1):
                got, hooked = layer_inputs[layer], eager.layer_inputs[layer]
                assert got.denoising_steps == hooked.denoising_steps == 10
                for name in FIELDS:
                    torch.testing.assert_close(
                        getattr(got, name), getattr(hooked, name), atol=0, rtol=0, msg=name
                    )
    finally:
        policy.close()


def test_the_one_head_extractor_is_pi05_grid():
    config = libero_pi05_config(tokenizer_max_length=TOKENS)
    policy = wrap(config, hooked_layers=(1,))
    try:
        chunk = policy.infer(observation(seed=4))
        for camera, columns in chunk.layout.vision.items():
            for head in (0, 3, 7):
                extractor = CompiledGrid(
                    policy.model, 1, head, columns, (16, 16), mode="uncompiled"
                )
                extractor.warm_up(chunk.layer_inputs[1])
                grid = extractor(chunk.layer_inputs[1]).numpy()
                expected = pi05_grid(policy.model, chunk, 1, head, camera)
                np.testing.assert_allclose(grid, expected, atol=1e-6, rtol=0)
                assert grid.std() > 0
    finally:
        policy.close()


def test_unknown_modes_and_cudagraphs_without_cuda_are_refused():
    config = libero_pi05_config(tokenizer_max_length=TOKENS)
    with pytest.raises(ValueError, match="compile_mode must be one of"):
        wrap(config, compile_mode="inductor")
    lerobot_policy = tiny_pi05_policy(config, seed=3)
    preprocessor, postprocessor = make_pi05_processors(config, STATS, WordTokenizer())
    with pytest.raises(
        Pi05CompileError, match="'cudagraphs' captures a CUDA graph.*not \\['cpu'\\]"
    ):
        Pi05Policy(lerobot_policy, preprocessor, postprocessor, compile_mode="cudagraphs")
    # the failed warm-up released the model: it can be wrapped again
    Pi05Policy(lerobot_policy, preprocessor, postprocessor).close()
    from knows_drake.policies.loading import load_vla

    with pytest.raises(ValueError, match="applies to the house VLA and pi0.5 only, not 'expert'"):
        load_vla("expert", compile_mode="default")


# ------------------------------------------------------------------ compiled (CPU: "default")

# Two denoising steps instead of ten: torch.compile traces the unrolled loop, and the tenth step
# adds nothing the second does not (the captured inputs are the last step's either way).
STEPS = 2


@pytest.fixture(scope="module")
def compiled_and_eager():
    config = libero_pi05_config(tokenizer_max_length=TOKENS, num_inference_steps=STEPS)
    eager = wrap(config, hooked_layers=(1,))
    compiled = wrap(config, hooked_layers=(1,), compile_mode="default")  # same weights
    yield compiled, eager
    compiled.close()
    eager.close()


@pytest.mark.slow  # torch.compile on the CPU: about 30 s cold, 15 s with inductor's cache
def test_compiled_chunk_gives_the_eager_actions_and_attention_grid(compiled_and_eager):
    compiled, eager = compiled_and_eager
    assert compiled.warmup_s > 0 and compiled.compile_report["compile_mode"] == "default"
    read_compiled, read_eager = compiled.attention_reader(1, 2), eager.attention_reader(1, 2)
    assert compiled.compile_report["extraction_warmup_s"]["1,2,agentview"] > 0
    for seed, instruction in ((0, INSTRUCTION), (5, "pick up the ramekin")):
        obs = observation(seed=seed, instruction=instruction)
        compiled.reset(seed=seed)
        eager.reset(seed=seed)  # the same seeded noise (the warm-up drew none)
        got, expected = compiled.infer(obs), eager.infer(obs)
        np.testing.assert_allclose(got.actions, expected.actions, atol=1e-4, rtol=0)
        for part in ("vision", "grid", "action_queries"):
            assert getattr(got.layout, part) == getattr(expected.layout, part)
        inputs, hooked = got.layer_inputs[1], expected.layer_inputs[1]
        assert inputs.denoising_steps == hooked.denoising_steps == STEPS
        for name in FIELDS:
            torch.testing.assert_close(
                getattr(inputs, name), getattr(hooked, name), atol=1e-4, rtol=0, msg=name
            )
        grid = read_compiled(got, instruction)
        np.testing.assert_allclose(grid, read_eager(expected, instruction), atol=1e-5, rtol=0)
        np.testing.assert_allclose(grid, read_eager(got, instruction), atol=1e-5, rtol=0)
        assert grid.shape == (16, 16) and grid.std() > 0
    assert compiled._captured == {}  # no hook fired: the inputs came out of the function


@pytest.mark.slow  # shares the compiled fixture
def test_a_change_after_capture_is_refused_not_recompiled(compiled_and_eager):
    compiled, _ = compiled_and_eager
    obs = observation(seed=1)
    for shape, got in (((1, 50, 16), r"\(1, 50, 16\)"), ((2, 50, 32), r"\(2, 50, 32\)")):
        with pytest.raises(
            Pi05CompileError,
            match=rf"compiled \(mode 'default'\) for noise \(1, 50, 32\) float32 on cpu; "
            rf"this call has {got} float32 on cpu.*build the policy again",
        ):
            compiled.infer(obs, noise=torch.zeros(shape))
    compiled.attention = "eager"
    with pytest.raises(Pi05CompileError, match="with sdpa attention; attention 'eager' needs"):
        compiled.infer(obs)
    compiled.attention = "sdpa"
    # any other guard that fails (here grad mode) raises instead of compiling again
    batch = compiled.preprocessor(observation_to_batch(obs))
    chunk = compiled._compiled
    _, inputs = chunk.static.flat_inputs(batch, torch.zeros(1, 50, 32))
    with torch.enable_grad(), pytest.raises(Pi05CompileError, match="would recompile"):
        chunk._captured(inputs)
    assert compiled.infer(obs).actions.shape == (50, 7)  # and it still runs as captured
