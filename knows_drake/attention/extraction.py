"""One head's action-query x vision-key attention, recomputed from hooked layer inputs.

The policies run attention through fused kernels (scaled_dot_product_attention, flash), which
never materialise the probabilities. Rather than slow the forward pass down with an eager
attention path, the policy hooks the input of the layer(s) of interest, and the probabilities
of one head are recomputed afterwards from that input: norm -> q/k projections -> RoPE at the
same absolute positions -> softmax(QK^T / sqrt(d)) over the same key set the model used. This
is exact (to fp32 rounding) and costs a few small matmuls, not a forward pass.

Three layers of code:

* the model-agnostic core (`attention_probabilities`, `vision_grid`, `kv_head_of`,
  `expand_kv_heads`): rotated queries and keys in, probabilities / a patch grid out;
* the house-VLA adapter (`extract_grid`, `all_grids`): from an ActionChunk's hooked layer
  inputs and the instruction (the key mask depends on which word tokens are padding);
* the Gemma adapter (`gemma_queries_keys`, `gemma_may_attend`,
  `gemma_attention_probabilities`) for transformers' Gemma-family attention modules, given the
  hidden states, position ids and mask that entered the module (a forward pre-hook with
  kwargs sees all three). pi0.5 (PaliGemma + Gemma expert) attends jointly across two modules
  per layer: there, call `gemma_queries_keys` on each module for its own tokens, concatenate
  the keys along the sequence, and hand them to `attention_probabilities`;
* the pi0.5 adapter (`Pi05LayerInputs`, `pi05_attention_probabilities`, `pi05_grid`,
  `pi05_all_grids`) does exactly that for lerobot's PaliGemmaWithExpertModel, from what
  `knows_drake.policies.pi05.Pi05Policy` hooks: the PaliGemma attention module's input of the
  prefix pass (which filled the KV cache) and the expert attention module's input of the final
  denoising step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

# An additive-mask entry at or below this means "may not attend": exp(-1e4 + any realistic
# logit) is exactly 0 in fp32, so a hard mask reproduces the eager softmax. (Masks in practice
# use finfo.min, -inf or openpi's -2.38e38.)
ADDITIVE_MASKED_AT_OR_BELOW = -1e4

# ------------------------------------------------------------------ the model-agnostic core


def kv_head_of(head: int, heads: int, kv_heads: int) -> int:
    """The KV head that query head `head` reads under grouped-query attention: consecutive query
    heads share one KV head, as torch.repeat_interleave / transformers' repeat_kv lay them out."""
    if kv_heads < 1 or heads % kv_heads:
        raise ValueError(f"{heads} query heads do not split into {kv_heads} KV groups")
    if not 0 <= head < heads:
        raise ValueError(f"no head {head}; the layer has {heads}")
    return head // (heads // kv_heads)


def expand_kv_heads(keys: torch.Tensor, heads: int) -> torch.Tensor:
    """(..., kv_heads, n_k, d) -> (..., heads, n_k, d), each KV head repeated for its group."""
    kv_heads = keys.shape[-3]
    if heads % kv_heads:
        raise ValueError(f"{heads} query heads do not split into {kv_heads} KV groups")
    return keys.repeat_interleave(heads // kv_heads, dim=-3)


def attention_probabilities(
    queries: torch.Tensor,
    keys: torch.Tensor,
    may_attend: torch.Tensor,
    scale: float,
    *,
    logit_softcap: float | None = None,
) -> torch.Tensor:
    """softmax(Q K^T * scale) in fp32, over exactly the keys the model attended to.

    queries (..., n_q, d) and keys (..., n_k, d) are rotated (RoPE applied) and belong to the
    same head (keys: that head's KV head); may_attend is bool, broadcastable to
    (..., n_q, n_k), True = may attend. Masked keys get exactly zero probability, so each row
    is normalised over the model's own key set: the result is the model's attention, not a
    renormalised view of it. `logit_softcap` is Gemma 2's tanh capping (None: none).
    """
    if may_attend.dtype != torch.bool:
        raise ValueError(
            f"may_attend must be a bool mask (True = may attend), got {may_attend.dtype}"
        )
    if queries.shape[-1] != keys.shape[-1]:
        raise ValueError(f"query and key widths differ: {queries.shape[-1]} vs {keys.shape[-1]}")
    if not bool(may_attend.any(-1).all()):
        raise ValueError("a query may attend to no key: its attention is undefined")
    return masked_attention_probabilities(
        queries, keys, may_attend, scale, logit_softcap=logit_softcap
    )


def masked_attention_probabilities(
    queries: torch.Tensor,
    keys: torch.Tensor,
    may_attend: torch.Tensor,
    scale: float,
    *,
    logit_softcap: float | None = None,
) -> torch.Tensor:
    """`attention_probabilities` without its checks of the mask's contents (a host sync,
    which a captured or compiled graph cannot hold): for callers whose mask is the model's own."""
    logits = torch.matmul(queries.float(), keys.float().transpose(-1, -2)) * scale
    if logit_softcap is not None:
        logits = torch.tanh(logits / logit_softcap) * logit_softcap
    return torch.softmax(logits.masked_fill(~may_attend, float("-inf")), dim=-1)


def vision_grid(
    probabilities: torch.Tensor, columns: tuple[int, int], grid: tuple[int, int]
) -> torch.Tensor:
    """(..., n_q, n_k) probabilities -> (..., rows, cols): one camera's key columns
    [start, stop) averaged over the action queries, in row-major patch order.

    Not renormalised over the camera: a cell is the mean probability mass its patch received,
    so how much a head looks at a camera at all stays visible.
    """
    start, stop = columns
    rows, cols = grid
    if stop - start != rows * cols:
        raise ValueError(f"columns {columns} do not hold a {rows} x {cols} grid")
    if not 0 <= start < stop <= probabilities.shape[-1]:
        raise ValueError(f"columns {columns} fall outside the {probabilities.shape[-1]} keys")
    per_patch = probabilities[..., start:stop].mean(-2)
    return per_patch.reshape(*per_patch.shape[:-1], rows, cols)


# ------------------------------------------------------------------ the house-VLA adapter


def _house_context(model, chunk, instruction: str, camera: str):
    """The chunk's layout and the action queries' key mask for `instruction`, validated."""
    layout = chunk.layout
    if layout is None:
        raise ValueError("the chunk carries no token layout; it did not come from HouseVlaPolicy")
    if camera not in layout.vision:
        raise ValueError(f"unknown camera {camera!r}; the layout has {sorted(layout.vision)}")
    config = model.config
    if layout.action_queries != (config.prefix_length, config.prefix_length + config.chunk):
        raise ValueError(f"the chunk's layout {layout.action_queries} is not this model's")
    device = next(model.parameters()).device
    # The mask depends on which word tokens are padding, i.e. on the instruction; the action
    # query rows of the model's own mask are the key set its softmax normalised over.
    word_ids = model.tokenize([instruction]).to(device)
    start, stop = layout.action_queries
    return layout, model.attention_mask(word_ids)[0, 0, start:stop]


def _house_layer_input(model, chunk, layer) -> torch.Tensor:
    layers = len(model.layers)
    if not isinstance(layer, (int, np.integer)) or not 0 <= layer < layers:
        raise ValueError(f"no layer {layer!r}; the model has {layers}")
    if layer not in chunk.layer_inputs:
        raise ValueError(
            f"layer {layer} was not hooked (hooked: {sorted(chunk.layer_inputs)}); build the "
            f"policy with hooked_layers=({layer},)"
        )
    hidden = chunk.layer_inputs[layer]
    config = model.config
    expected = (1, config.prefix_length + config.chunk, config.width)
    if tuple(hidden.shape) != expected:
        raise ValueError(f"layer {layer}'s input is {tuple(hidden.shape)}, expected {expected}")
    return hidden


def house_queries_keys(model, hidden: torch.Tensor, layer: int):
    """Rotated q (heads, L, d), k (kv_heads, L, d) of `layer`, as its forward computed them
    (same modules, same dtype, positions arange(L))."""
    block = model.layers[layer]
    positions = torch.arange(hidden.shape[1], device=hidden.device)
    queries, keys = block.attention.queries_keys(block.input_norm(hidden), positions)
    return queries[0], keys[0]


@torch.no_grad()
def extract_grid(
    model, chunk, instruction: str, layer: int, head: int, camera: str = "agentview"
) -> np.ndarray:
    """(rows, cols) grid of query head `head` of `layer`: its attention from the action queries
    to `camera`'s patches, averaged over the queries, recomputed from the chunk's hooked input
    of that layer. `model` is the policy's HouseVla (policy.model), `instruction` the one the
    chunk was inferred for."""
    layout, may_attend = _house_context(model, chunk, instruction, camera)
    hidden = _house_layer_input(model, chunk, layer)
    config = model.config
    kv_head = kv_head_of(head, config.heads, config.kv_heads)
    queries, keys = house_queries_keys(model, hidden, layer)
    start, stop = layout.action_queries
    probabilities = attention_probabilities(
        queries[head, start:stop], keys[kv_head], may_attend, 1.0 / math.sqrt(config.head_dim)
    )
    grid = vision_grid(probabilities, layout.vision[camera], layout.grid[camera])
    return grid.cpu().numpy().astype(np.float64)


@torch.no_grad()
def all_grids(model, chunk, instruction: str, camera: str = "agentview") -> np.ndarray:
    """(layers, heads, rows, cols): `extract_grid` for every (layer, head) at once, for head
    selection. Needs every layer hooked (HouseVlaPolicy(model, hooked_layers=range(layers)))."""
    layout, may_attend = _house_context(model, chunk, instruction, camera)
    missing = [i for i in range(len(model.layers)) if i not in chunk.layer_inputs]
    if missing:
        raise ValueError(
            f"all_grids needs every layer hooked; layers {missing} were not "
            f"(build the policy with hooked_layers=range({len(model.layers)}))"
        )
    config = model.config
    start, stop = layout.action_queries
    grids = []
    for layer in range(len(model.layers)):
        queries, keys = house_queries_keys(model, _house_layer_input(model, chunk, layer), layer)
        probabilities = attention_probabilities(
            queries[:, start:stop],
            expand_kv_heads(keys, config.heads),
            may_attend,
            1.0 / math.sqrt(config.head_dim),
        )
        grids.append(vision_grid(probabilities, layout.vision[camera], layout.grid[camera]))
    return torch.stack(grids).cpu().numpy().astype(np.float64)


# ------------------------------------------------------------------ the Gemma adapter


def gemma_queries_keys(
    attention,
    hidden_states: torch.Tensor,
    position_ids: torch.Tensor,
    rotary_embedding: Callable | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotated queries (B, heads, L, d) and keys (B, kv_heads, L, d) of a transformers
    Gemma-family attention module, recomputed as its forward does: q_proj / k_proj -> heads ->
    q_norm / k_norm (Gemma 3, where present) -> RoPE at the absolute `position_ids`.

    hidden_states (B, L, hidden) are the module's input (after the decoder layer's input norm);
    position_ids (B, L) or (L,). rotary_embedding(x, position_ids) -> (cos, sin) is the model's
    rotary module (model.rotary_emb; older transformers keep it on the attention module, which
    is used when None). Gemma 3's per-layer-type RoPE: pass
    functools.partial(model.rotary_emb, layer_type=attention.layer_type).
    """
    # lazy: transformers takes seconds to import (only the pi0.5 backend needs it)
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    rotary = (
        rotary_embedding if rotary_embedding is not None else getattr(attention, "rotary_emb", None)
    )
    if rotary is None:
        raise ValueError("the attention module has no rotary embedding: pass the model's")
    if hidden_states.ndim != 3:
        raise ValueError(f"hidden_states must be (B, L, hidden), got {tuple(hidden_states.shape)}")
    batch, length, _ = hidden_states.shape
    position_ids = position_ids if position_ids.ndim == 2 else position_ids[None]
    if position_ids.shape[-1] != length:
        raise ValueError(f"{position_ids.shape[-1]} position ids for {length} tokens")
    shape = (batch, length, -1, attention.head_dim)
    queries = attention.q_proj(hidden_states).view(shape).transpose(1, 2)
    keys = attention.k_proj(hidden_states).view(shape).transpose(1, 2)
    if hasattr(attention, "q_norm"):
        queries, keys = attention.q_norm(queries), attention.k_norm(keys)
    cos, sin = rotary(hidden_states, position_ids.to(hidden_states.device))
    return apply_rotary_pos_emb(queries, keys, cos, sin)


def gemma_may_attend(
    attention_mask: torch.Tensor | None, attention, query_length: int, key_length: int
) -> torch.Tensor:
    """The bool may-attend mask (B or 1, 1, query_length, key_length) of the 4-D mask a Gemma
    attention module received: bool masks as they are (True = may attend); additive float masks
    as 0 = may attend, <= ADDITIVE_MASKED_AT_OR_BELOW = may not (anything else is a bias, not a
    mask, and refused); None as the fused paths read it: causal if the module is causal
    (transformers' eager path is always handed a materialised mask)."""
    if attention_mask is None:
        if getattr(attention, "is_causal", True):
            return torch.ones(query_length, key_length, dtype=torch.bool).tril()[None, None]
        return torch.ones(1, 1, query_length, key_length, dtype=torch.bool)
    if attention_mask.ndim != 4:
        raise ValueError(
            f"pass the 4-D mask the attention module received, got {tuple(attention_mask.shape)}"
        )
    mask = attention_mask[..., :key_length]  # static caches pad the key axis
    if mask.shape[-2:] != (query_length, key_length):
        raise ValueError(f"mask {tuple(mask.shape)} is not {query_length} x {key_length}")
    if mask.dtype == torch.bool:
        return mask
    if not mask.is_floating_point():
        raise ValueError(f"a mask must be bool or additive float, got {mask.dtype}")
    attend, masked = mask == 0, mask <= ADDITIVE_MASKED_AT_OR_BELOW
    if not bool((attend | masked).all()):
        raise ValueError("the additive mask holds values other than 0 and a large negative")
    return attend


@torch.no_grad()
def gemma_attention_probabilities(
    attention,
    hidden_states: torch.Tensor,
    position_ids: torch.Tensor,
    attention_mask: torch.Tensor | None,
    rotary_embedding: Callable | None = None,
    *,
    query_rows: slice = slice(None),
) -> torch.Tensor:
    """(B, heads, n_q, L) fp32 attention probabilities of a Gemma-family attention module for
    the `query_rows` queries over all its keys, recomputed from the inputs it received (see
    gemma_queries_keys, gemma_may_attend); scale and logit soft-capping are the module's own
    (`scaling`, `attn_logit_softcapping`), as its eager path uses them. For a grid:
    vision_grid(probabilities[b, head], columns, grid)."""
    queries, keys = gemma_queries_keys(attention, hidden_states, position_ids, rotary_embedding)
    length = hidden_states.shape[1]
    may_attend = gemma_may_attend(attention_mask, attention, length, length)
    scale = getattr(attention, "scaling", None) or attention.head_dim**-0.5
    return attention_probabilities(
        queries[:, :, query_rows],
        expand_kv_heads(keys, queries.shape[1]),
        may_attend[..., query_rows, :].to(queries.device),
        scale,
        logit_softcap=getattr(attention, "attn_logit_softcapping", None),
    )


# ------------------------------------------------------------------ the pi0.5 adapter


@dataclass(frozen=True, eq=False)
class Pi05LayerInputs:
    """What one pi0.5 layer's two attention modules received (batch-first tensors, detached).

    pi0.5 runs the prefix (images + language) once per chunk through the PaliGemma language
    model, filling a KV cache; each denoising step then runs the 50 action tokens through the
    Gemma expert, whose attention reads [cached prefix keys | its own action keys]. KNOWS reads
    the expert's queries at the final denoising step.

    prefix_hidden: (B, Lp, W_vlm), the PaliGemma layer's attention input (after its RMSNorm);
    prefix_position_ids: (B, Lp); prefix_attention_mask: (B, 1, Lp, Lp), the 4-D mask of the
    prefix pass; suffix_hidden: (B, Ls, W_expert), the expert layer's attention input at the
    final denoising step (after its AdaRMS norm, conditioned on that step's time);
    suffix_position_ids: (B, Ls) (absolute: they continue after the prefix);
    suffix_attention_mask: (B, 1, Ls, Lp + Ls), the 4-D mask the expert attention used over
    [prefix keys | action keys]; denoising_steps: how many expert passes the chunk took (the
    captured one is the last).
    """

    prefix_hidden: torch.Tensor
    prefix_position_ids: torch.Tensor
    prefix_attention_mask: torch.Tensor | None
    suffix_hidden: torch.Tensor
    suffix_position_ids: torch.Tensor
    suffix_attention_mask: torch.Tensor | None
    denoising_steps: int = 1


def _pi05_modules(model, layer):
    """(VLM attention, its rotary module, expert attention, its rotary module) of `layer` of a
    lerobot PaliGemmaWithExpertModel (PI05Policy.model.paligemma_with_expert)."""
    language_model = model.paligemma.model.language_model
    expert = model.gemma_expert.model
    layers = len(language_model.layers)
    if not isinstance(layer, (int, np.integer)) or not 0 <= layer < layers:
        raise ValueError(f"no layer {layer!r}; the model has {layers}")
    vlm, action = language_model.layers[layer].self_attn, expert.layers[layer].self_attn
    if vlm.head_dim != action.head_dim:
        raise ValueError(f"head widths differ: {vlm.head_dim} (VLM) vs {action.head_dim}")
    if vlm.config.num_key_value_heads != action.config.num_key_value_heads:
        raise ValueError("the VLM and the expert have different numbers of KV heads")
    return vlm, language_model.rotary_emb, action, expert.rotary_emb


@torch.no_grad()
def pi05_attention_probabilities(model, inputs: Pi05LayerInputs, layer: int) -> torch.Tensor:
    """(B, heads, Ls, Lp + Ls) fp32: the expert's action queries' attention over [prefix keys |
    action keys] at `layer`, recomputed from the hooked inputs as the expert attention module
    computes it: expert q_proj + RoPE at the suffix's absolute positions; prefix keys as the
    cache holds them (VLM k_proj + RoPE at the prefix positions); action keys (expert k_proj +
    RoPE); the single KV head expanded to the query heads; the expert's scaling; softmax over
    the keys its 4-D mask lets each query see. `model` is PI05Policy.model.paligemma_with_expert.
    """
    vlm, vlm_rotary, action, action_rotary = _pi05_modules(model, layer)
    _, prefix_keys = gemma_queries_keys(
        vlm, inputs.prefix_hidden, inputs.prefix_position_ids, vlm_rotary
    )
    queries, action_keys = gemma_queries_keys(
        action, inputs.suffix_hidden, inputs.suffix_position_ids, action_rotary
    )
    keys = torch.cat([prefix_keys, action_keys], dim=2)
    may_attend = gemma_may_attend(
        inputs.suffix_attention_mask, action, queries.shape[2], keys.shape[2]
    )
    scale = getattr(action, "scaling", None) or action.head_dim**-0.5
    return attention_probabilities(
        queries,
        expand_kv_heads(keys, queries.shape[1]),
        may_attend.to(queries.device),
        scale,
        logit_softcap=getattr(action, "attn_logit_softcapping", None),
    )


def _pi05_context(chunk, layer, camera: str):
    layout = chunk.layout
    if layout is None:
        raise ValueError("the chunk carries no token layout; it did not come from Pi05Policy")
    if camera not in layout.vision:
        raise ValueError(f"unknown camera {camera!r}; the layout has {sorted(layout.vision)}")
    if layer not in chunk.layer_inputs:
        raise ValueError(
            f"layer {layer} was not hooked (hooked: {sorted(chunk.layer_inputs)}); build the "
            f"policy with hooked_layers=({layer},)"
        )
    inputs = chunk.layer_inputs[layer]
    if not isinstance(inputs, Pi05LayerInputs):
        raise ValueError(f"layer {layer}'s hooked input is not a Pi05LayerInputs")
    prefix = inputs.prefix_hidden.shape[1]
    expected = (prefix, prefix + inputs.suffix_hidden.shape[1])
    if tuple(layout.action_queries) != expected:
        raise ValueError(f"the chunk's layout {layout.action_queries} does not match {expected}")
    return layout, inputs


@torch.no_grad()
def pi05_grid(model, chunk, layer: int, head: int, camera: str = "agentview") -> np.ndarray:
    """(rows, cols) grid of query head `head` of the expert at `layer`: the attention of the
    action queries (final denoising step) to `camera`'s patch tokens, averaged over the queries
    and not renormalised (see `vision_grid`), in the orientation of the image the model saw
    (Pi05Policy.grid_to_upright turns it back). `model` is
    PI05Policy.model.paligemma_with_expert; `chunk` an ActionChunk from Pi05Policy."""
    layout, inputs = _pi05_context(chunk, layer, camera)
    action = model.gemma_expert.model.layers[layer].self_attn
    heads = action.config.num_attention_heads
    if not 0 <= head < heads:
        raise ValueError(f"no head {head}; the layer has {heads}")
    probabilities = pi05_attention_probabilities(model, inputs, layer)
    grid = vision_grid(probabilities[0, head], layout.vision[camera], layout.grid[camera])
    return grid.cpu().numpy().astype(np.float64)


@torch.no_grad()
def pi05_all_grids(model, chunk, camera: str = "agentview") -> np.ndarray:
    """(layers, heads, rows, cols): `pi05_grid` of every expert (layer, head); needs every layer
    hooked (Pi05Policy(..., hooked_layers="all"))."""
    layers = len(model.gemma_expert.model.layers)
    missing = [i for i in range(layers) if i not in chunk.layer_inputs]
    if missing:
        raise ValueError(
            f"pi05_all_grids needs every layer hooked; layers {missing} were not "
            "(build the policy with hooked_layers='all')"
        )
    grids = []
    for layer in range(layers):
        layout, inputs = _pi05_context(chunk, layer, camera)
        probabilities = pi05_attention_probabilities(model, inputs, layer)
        grids.append(vision_grid(probabilities[0], layout.vision[camera], layout.grid[camera]))
    return torch.stack(grids).cpu().numpy().astype(np.float64)
