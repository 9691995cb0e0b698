"""Attention extraction: recomputation from hooked inputs equals eagerly materialised attention
(house VLA and transformers Gemma, fp32, CPU, 1e-5), with the fused forward pass untouched."""

import math

import numpy as np
import pytest
import torch
from torch.nn import functional

from knows_drake.attention.extraction import (
    all_grids,
    attention_probabilities,
    expand_kv_heads,
    extract_grid,
    gemma_attention_probabilities,
    gemma_may_attend,
    kv_head_of,
    vision_grid,
)
from knows_drake.policies import house_vla
from knows_drake.policies.house_vla import (
    HouseVla,
    HouseVlaConfig,
    HouseVlaPolicy,
    build_vocabulary,
)
from knows_drake.policies.interface import ActionChunk, Observation

INSTRUCTIONS = ("put the bowl on the plate", "pick up the milk and place it in the basket")
TOLERANCE = 1e-5


def tiny_config() -> HouseVlaConfig:
    # 16 x 16 agent-view and 8 x 8 wrist grids at 32 px; 16 word slots, so the 6-word
    # instruction leaves 10 padded word tokens that the mask must exclude.
    return HouseVlaConfig.for_image_size(
        32, width=32, layers=2, heads=4, kv_heads=2, chunk=4,
        vocabulary=build_vocabulary(INSTRUCTIONS),
    )  # fmt: skip


def observation(seed=0, instruction=INSTRUCTIONS[0]) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8), instruction)


class EagerRecorder:
    """Stands in for torch.nn.functional inside house_vla: scaled_dot_product_attention
    materialised eagerly, its probabilities (heads, L, L) recorded once per layer call."""

    def __init__(self):
        self.probabilities = []

    def __getattr__(self, name):
        return getattr(functional, name)

    def scaled_dot_product_attention(self, q, k, v, attn_mask):
        logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
        probabilities = torch.softmax(logits.masked_fill(~attn_mask, float("-inf")), -1)
        self.probabilities.append(probabilities[0])
        return probabilities @ v


@pytest.fixture(scope="module")
def house():
    """A random tiny house VLA, a fused hooked chunk, and the eager reference of that step."""
    torch.manual_seed(0)
    model = HouseVla(tiny_config())
    unhooked = HouseVlaPolicy(model).infer(observation())
    policy = HouseVlaPolicy(model, hooked_layers=(0, 1))
    chunk = policy.infer(observation())
    recorder = EagerRecorder()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(house_vla, "functional", recorder)
        eager = policy.infer(observation())
    return model, unhooked, chunk, eager, recorder.probabilities


def eager_grids(probabilities, layout, camera) -> np.ndarray:
    """(layers, heads, rows, cols) straight from the materialised probabilities."""
    (q0, q1), (v0, v1) = layout.action_queries, layout.vision[camera]
    rows, cols = layout.grid[camera]
    return np.stack(
        [p[:, q0:q1, v0:v1].mean(1).reshape(-1, rows, cols).numpy() for p in probabilities]
    )


def test_hooks_leave_the_fused_forward_pass_unchanged(house):
    _, unhooked, chunk, eager, probabilities = house
    np.testing.assert_array_equal(chunk.actions, unhooked.actions)
    assert sorted(chunk.layer_inputs) == [0, 1]
    assert len(probabilities) == 2  # the eager reference really replaced both layers' SDPA
    np.testing.assert_allclose(eager.actions, chunk.actions, atol=TOLERANCE)


@pytest.mark.parametrize("camera", ["agentview", "wrist"])
def test_house_grids_equal_eager_attention(house, camera):
    model, _, chunk, _, probabilities = house
    expected = eager_grids(probabilities, chunk.layout, camera)
    grids = all_grids(model, chunk, INSTRUCTIONS[0], camera)
    rows, cols = chunk.layout.grid[camera]
    assert grids.shape == (2, 4, rows, cols) and grids.dtype == np.float64
    assert np.abs(grids - expected).max() < TOLERANCE
    for layer in range(2):
        for head in range(4):  # heads 0, 1 read KV head 0; heads 2, 3 KV head 1
            grid = extract_grid(model, chunk, INSTRUCTIONS[0], layer, head, camera)
            assert np.abs(grid - expected[layer, head]).max() < TOLERANCE


def test_house_grid_ignoring_the_padding_mask_would_differ(house):
    """The tolerance is tight enough to catch a softmax over the wrong key set."""
    model, _, chunk, _, probabilities = house
    layout = chunk.layout
    expected = eager_grids(probabilities, layout, "agentview")
    (q0, q1), length = layout.action_queries, tiny_config().prefix_length + 4
    everything = torch.ones(q1 - q0, length, dtype=torch.bool)
    for layer, block in enumerate(model.layers):
        hidden = chunk.layer_inputs[layer]
        with torch.no_grad():
            q, k = block.attention.queries_keys(block.input_norm(hidden), torch.arange(length))
        unmasked = attention_probabilities(
            q[0, :, q0:q1], expand_kv_heads(k[0], 4), everything, 1 / math.sqrt(8)
        )
        grids = vision_grid(unmasked, layout.vision["agentview"], layout.grid["agentview"])
        assert np.abs(grids.numpy() - expected[layer]).max() > 10 * TOLERANCE


def test_house_extraction_refuses_bad_inputs(house):
    model, _, chunk, _, _ = house
    with pytest.raises(ValueError, match="no layer 2"):
        extract_grid(model, chunk, INSTRUCTIONS[0], 2, 0)
    with pytest.raises(ValueError, match="no layer -1"):
        extract_grid(model, chunk, INSTRUCTIONS[0], -1, 0)
    with pytest.raises(ValueError, match="no head 4"):
        extract_grid(model, chunk, INSTRUCTIONS[0], 0, 4)
    with pytest.raises(ValueError, match="unknown camera 'overhead'"):
        extract_grid(model, chunk, INSTRUCTIONS[0], 0, 0, camera="overhead")
    only_last = ActionChunk(chunk.actions, {1: chunk.layer_inputs[1]}, chunk.layout)
    with pytest.raises(ValueError, match="layer 0 was not hooked"):
        extract_grid(model, only_last, INSTRUCTIONS[0], 0, 0)
    with pytest.raises(ValueError, match="needs every layer hooked; layers \\[0\\]"):
        all_grids(model, only_last, INSTRUCTIONS[0])
    with pytest.raises(ValueError, match="no token layout"):
        extract_grid(model, ActionChunk(chunk.actions, chunk.layer_inputs), INSTRUCTIONS[0], 0, 0)
    truncated = ActionChunk(chunk.actions, {0: chunk.layer_inputs[0][:, :-1]}, chunk.layout)
    with pytest.raises(ValueError, match="expected"):
        extract_grid(model, truncated, INSTRUCTIONS[0], 0, 0)


def test_core_refuses_bad_inputs():
    q, k = torch.zeros(2, 4), torch.zeros(3, 4)
    with pytest.raises(ValueError, match="bool mask"):
        attention_probabilities(q, k, torch.ones(2, 3), 0.5)
    with pytest.raises(ValueError, match="no key"):
        attention_probabilities(q, k, torch.tensor([[True] * 3, [False] * 3]), 0.5)
    with pytest.raises(ValueError, match="widths differ"):
        attention_probabilities(q, torch.zeros(3, 5), torch.ones(2, 3, dtype=torch.bool), 0.5)
    probabilities = torch.full((2, 6), 1 / 6)
    with pytest.raises(ValueError, match="do not hold a 2 x 2 grid"):
        vision_grid(probabilities, (0, 3), (2, 2))
    with pytest.raises(ValueError, match="outside"):
        vision_grid(probabilities, (4, 8), (2, 2))
    with pytest.raises(ValueError, match="KV groups"):
        kv_head_of(0, 4, 3)
    assert [kv_head_of(h, 8, 2) for h in range(8)] == [0, 0, 0, 0, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="values other than 0"):
        gemma_may_attend(torch.full((1, 1, 2, 2), 0.5), None, 2, 2)
    with pytest.raises(ValueError, match="4-D mask"):
        gemma_may_attend(torch.ones(1, 2, dtype=torch.bool), None, 2, 2)


# ------------------------------------------------------------------ transformers Gemma

# 16 "vision" tokens (a 4 x 4 grid), 4 "text" tokens, 4 "action" queries. Positions start at 7;
# with the pi0.5-style mask they also jump by 4 before the actions (as padding gaps do): RoPE is
# relative, so a uniform offset alone could not matter, but a gap makes wrong positions visible.
# (Under a plain causal mask a gap would read as a packed second sequence, so none there.)
VISION, GRID, QUERIES, LENGTH = (0, 16), (4, 4), slice(20, 24), 24
CONTIGUOUS = torch.arange(7, 7 + LENGTH)[None]
GAPPED = torch.tensor([7 + i for i in range(20)] + [7 + 24 + i for i in range(4)])[None]


def gemma_model(family: str):
    transformers = pytest.importorskip("transformers")
    sizes = dict(
        vocab_size=50, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
        num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=128,
        attn_implementation="eager",
    )  # fmt: skip
    if family == "gemma":
        config = transformers.GemmaConfig(**sizes)
        model_class = transformers.GemmaModel
    else:  # scale 1/sqrt(32) != 1/sqrt(head_dim), a 6-token sliding window in layer 0
        softcap = 1.0 if family == "gemma2-softcap" else None
        config = transformers.Gemma2Config(
            **sizes, query_pre_attn_scalar=32, attn_logit_softcapping=softcap, sliding_window=6
        )
        model_class = transformers.Gemma2Model
    torch.manual_seed(3)
    model = model_class(config).eval()
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if "norm" in name:  # norms start at zero ((1 + w) scaling): make them matter
                parameter.normal_(0.0, 0.5)
            if "q_proj" in name or "k_proj" in name:  # logits of order 1, not 0.1: peaked
                parameter.mul_(4.0)
    return model


def prefix_lm_mask() -> torch.Tensor:
    """pi0.5-style additive mask: vision + text attend both ways (text token 19 is padding),
    actions see the prefix and each other; the prefix never sees the actions."""
    attend = torch.zeros(LENGTH, LENGTH, dtype=torch.bool)
    attend[:20, :20] = True
    attend[20:, :] = True
    attend[:, 19] = False
    attend[19, 19] = True  # the padded token still needs some key of its own
    return torch.where(attend, 0.0, torch.finfo(torch.float32).min)[None, None]


def run_capturing(model, embeddings, mask, positions):
    """The model's output and, per layer, the kwargs its attention module was called with."""
    captured = {}

    def hook(module, args, kwargs):
        captured[module.layer_idx] = kwargs

    handles = [
        layer.self_attn.register_forward_pre_hook(hook, with_kwargs=True) for layer in model.layers
    ]
    try:
        with torch.no_grad():
            output = model(
                inputs_embeds=embeddings, attention_mask=mask, position_ids=positions,
                use_cache=False, output_attentions=model.config._attn_implementation == "eager",
            )  # fmt: skip
    finally:
        for handle in handles:
            handle.remove()
    return output, captured


def recompute(model, layer, kwargs, position_ids=None):
    return gemma_attention_probabilities(
        model.layers[layer].self_attn,
        kwargs["hidden_states"],
        kwargs["position_ids"] if position_ids is None else position_ids,
        kwargs["attention_mask"],
        model.rotary_emb,
        query_rows=QUERIES,
    )


@pytest.mark.parametrize(
    "family, masking",
    [
        ("gemma", "causal"),
        ("gemma", "prefix-lm"),
        ("gemma2", "causal"),
        ("gemma2", "prefix-lm"),
        ("gemma2-softcap", "prefix-lm"),
    ],
)
def test_gemma_recomputation_equals_eager_attention_under_fused_kernels(family, masking):
    model = gemma_model(family)
    torch.manual_seed(4)
    embeddings = torch.randn(1, LENGTH, 64)
    mask, positions = (prefix_lm_mask(), GAPPED) if masking == "prefix-lm" else (None, CONTIGUOUS)
    eager, eager_inputs = run_capturing(model, embeddings, mask, positions)
    captures = [eager_inputs]
    # transformers' SDPA path drops Gemma 2's soft-capping, so only the uncapped models have a
    # fused forward pass equal to the eager one (which is what makes hooking it valid).
    if family != "gemma2-softcap":
        model.set_attn_implementation("sdpa")
        fused, fused_inputs = run_capturing(model, embeddings, mask, positions)
        difference = (fused.last_hidden_state - eager.last_hidden_state).abs().max().item()
        assert difference < TOLERANCE
        captures.append(fused_inputs)
        if family == "gemma" and masking == "causal":
            assert fused_inputs[0]["attention_mask"] is None  # the is_causal path is exercised
    for layer in range(2):
        reference = eager.attentions[layer][:, :, QUERIES]  # (1, heads, 4, LENGTH)
        for inputs in captures:
            probabilities = recompute(model, layer, inputs[layer])
            assert probabilities.dtype == torch.float32
            assert (probabilities - reference).abs().max().item() < TOLERANCE
            for head in range(4):
                grid = vision_grid(probabilities[0, head], VISION, GRID)
                expected = reference[0, head, :, VISION[0] : VISION[1]].mean(0).reshape(GRID)
                assert (grid - expected).abs().max().item() < TOLERANCE
    if family == "gemma2-softcap":  # the cap matters here, so the test would catch its omission
        attention = model.layers[1].self_attn
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(attention, "attn_logit_softcapping", None)
            uncapped = recompute(model, 1, eager_inputs[1])
        reference = eager.attentions[1][:, :, QUERIES]
        assert (uncapped - reference).abs().max().item() > 10 * TOLERANCE
    if masking == "prefix-lm":  # positions are absolute: recomputing at 0..L-1 is wrong
        wrong = recompute(model, 1, captures[-1][1], position_ids=torch.arange(LENGTH)[None])
        reference = eager.attentions[1][:, :, QUERIES]
        assert (wrong - reference).abs().max().item() > 10 * TOLERANCE
