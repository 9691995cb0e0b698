"""pi0.5 inference at static shapes: compiled (torch.compile) or captured in one CUDA graph, with
what attention extraction needs as explicit outputs, and a captured one-head extraction.

lerobot's `PI05Pytorch.sample_actions` runs a chunk as some 10,000 small kernels (measured on
an H100: 309 ms a chunk, of which the kernels fill less than half; the host spends the rest
launching them). It cannot be captured as it stands: its masks are built with
`torch.tensor(python_list, device=...)` (a host-to-device copy, which a CUDA graph cannot
hold), its KV cache is a DynamicCache cloned at every step, the attention kernel is switched by
assigning config attributes inside the call, and the hooked layer inputs leave through Python
side effects.

`StaticChunk` is the same computation as a function of tensors:
(images..., image masks..., tokens, token mask, noise) -> (noise after the Euler steps, the
masks and positions both passes used, the hooked layers' attention inputs), made of a prefix
pass (`prefix`) and one Euler step (`step`) called `num_inference_steps` times. It calls lerobot's
and transformers' own modules (SigLIP tower and projector, embeddings, every decoder layer's
norms, attention module, MLP and gated residuals, the rotary embeddings, the action and time
projections) in lerobot's order and dtypes, and replaces only the orchestration:

* the prefix pass as PiGemmaModel.forward does it with use_cache=True (the last layer's MLP,
  whose output nothing reads, is skipped); the cache is a list of each layer's rotated keys and
  values, and each denoising step's attention reads [prefix keys | its own keys] by
  concatenation, as the cloned DynamicCache does;
* the constant masks (the prefix's all-zero and the suffix's [1, 0, ...] autoregressive masks)
  are built on the device before capture, and so are the ten Euler times (1 + step * dt, cast
  to float32 as lerobot's `torch.tensor(time, dtype=torch.float32)`);
* each decoder layer's forward is written out (`_decoder_layer`, mirroring
  `_PiGemmaDecoderLayerBase.forward`) so that the attention module's input, after its norm, is
  returned rather than hooked; the attention module is called through `.forward`, so the
  eager path's hooks never fire here;
* the attention kernel ("sdpa" or "eager") is fixed when the chunk is built, with lerobot's
  float32 additive mask cast to the compute dtype for SDPA (`sdpa_mask`).

`CompiledChunk` runs it in one of PI05_COMPILE_MODES: torch.compile with mode "default",
"reduce-overhead" or "max-autotune" (fullgraph, static shapes; the prefix and the step compiled
apart, so the step is traced once, not ten times; "reduce-overhead" and "max-autotune" replay
each in a CUDA graph), or "cudagraphs": the whole uncompiled chunk recorded into one
torch.cuda.CUDAGraph (no compiler; CUDA only), replayed with the inputs copied into its static
buffers. The input signature (shape, dtype, device of every
tensor) is fixed at warm-up; a call with another is refused (`Pi05CompileError`) instead of
recompiling (seconds to minutes) or replaying a graph recorded for other shapes, and compiled
calls run under torch.compiler's "fail_on_recompile" stance, so any other guard failure (a
changed attention kernel, train mode, grad mode) raises too. Outputs are cloned out of graph
memory, so a chunk's tensors survive the next chunk.

`CompiledGrid` is one (layer, head, camera) attention grid as a function of a chunk's
Pi05LayerInputs (the recomputation of `knows_drake.attention.extraction.pi05_grid`, for one
head, without its data-dependent validity checks: the mask is the chunk's own), compiled or
captured the same way.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import torch

from knows_drake.attention.extraction import (
    Pi05LayerInputs,
    gemma_queries_keys,
    kv_head_of,
    masked_attention_probabilities,
    vision_grid,
)
from knows_drake.policies.compiled_calls import (
    STATIC_MODES,
    TORCH_COMPILE_MODES,
    CapturedCall,
    CompiledCallError,
    torch_compile,
)


class Pi05CompileError(CompiledCallError):
    """A compiled pi0.5 call that cannot run as captured (other shapes, another setting)."""


# ------------------------------------------------------------------ the static function


def sdpa_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """lerobot's float32 additive mask (0 / -2.38e38) in the attention's compute dtype.

    On CUDA, SDPA's memory-efficient kernel (the one that takes a mask) refuses a bias whose
    dtype differs from the query's ("invalid dtype for bias - should match query's dtype"); the
    eager path simply promotes. Masked entries stay finite (clamped to the dtype's lowest), so a
    query row with no visible key (lerobot's padded language tokens) keeps finite logits, as in
    fp32, instead of turning into NaN.
    """
    return mask.to(dtype).clamp_min(torch.finfo(dtype).min)


class _Cache:
    """What DynamicCache does for one pass: the prefix pass records each layer's rotated keys
    and values; an expert pass (`prefix` given) prepends the prefix's to its own, as the
    clone of the prefix cache that lerobot makes for each denoising step does."""

    def __init__(self, prefix: dict | None = None):
        self.prefix = prefix
        self.layers: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def update(self, keys, values, layer_idx, *args, **kwargs):
        if self.prefix is None:
            self.layers[layer_idx] = (keys, values)
            return keys, values
        prefix_keys, prefix_values = self.prefix[layer_idx]
        return torch.cat([prefix_keys, keys], dim=-2), torch.cat([prefix_values, values], dim=-2)


def _decoder_layer(layer, hidden, mask, position_embeddings, cache, cond, *, attention_only=False):
    """`_PiGemmaDecoderLayerBase.forward` (lerobot's pi_gemma.py), returning also the attention
    module's input (after the input norm): (output, attention input)."""
    from lerobot.policies.pi_gemma import _gated_residual

    residual = hidden
    normed, gate = layer.input_layernorm(hidden, cond=cond)
    attended, _ = layer.self_attn.forward(
        normed,
        position_embeddings=position_embeddings,
        attention_mask=mask,
        past_key_values=cache,
    )
    if attention_only:
        return None, normed
    hidden = _gated_residual(residual, attended, gate)
    residual = hidden
    hidden, gate = layer.post_attention_layernorm(hidden, cond=cond)
    hidden = layer.mlp(hidden)
    return _gated_residual(residual, hidden, gate), normed


class StaticChunk:
    """lerobot's PI05Pytorch.sample_actions (without real-time chunking) as a function of
    tensors at static shapes (`prefix`, then `step` per Euler step); see the module
    docstring. `policy` is a lerobot PI05Policy; `hooked_layers` the layers whose attention
    inputs come out; `attention` "sdpa" or "eager".

    `__call__(*inputs)` takes `flat_inputs(...)`'s tuple and returns
    (x_0 (B, chunk_size, max_action_dim) float32, prefix positions (B, Lp), prefix 4-D mask,
    suffix positions (B, Ls), suffix 4-D mask, the hooked layers' prefix attention inputs...,
    their final-step expert attention inputs...); `layer_inputs` turns the tail into
    Pi05LayerInputs."""

    def __init__(self, policy, hooked_layers: Sequence[int], attention: str):
        if attention not in ("sdpa", "eager"):
            raise ValueError(f"attention must be 'sdpa' or 'eager', got {attention!r}")
        if (
            getattr(policy.config, "rtc_config", None) is not None
            and policy.config.rtc_config.enabled
        ):
            raise Pi05CompileError("real-time chunking (rtc_config.enabled) has no static path")
        self.policy = policy
        self.model = policy.model  # PI05Pytorch
        self.config = policy.config
        self.hooked_layers = tuple(hooked_layers)
        self.attention = attention
        self.num_steps = int(self.config.num_inference_steps)
        self.chunk_size = int(self.config.chunk_size)
        self.dt = -1.0 / self.num_steps
        device = next(policy.parameters()).device
        self.device = device
        # lerobot: time = 1.0 + step * dt (a Python float) -> torch.tensor(time, float32)
        self.times = torch.tensor(
            [1.0 + step * self.dt for step in range(self.num_steps)],
            dtype=torch.float32,
            device=device,
        )
        # embed_suffix's autoregressive mask [1, 0, ..., 0], in the action embedding's dtype
        suffix_ar = torch.zeros(1, self.chunk_size, dtype=self.model.action_in_proj.weight.dtype)
        suffix_ar[0, 0] = 1
        self.suffix_ar = suffix_ar.to(device)
        pwe = self.model.paligemma_with_expert
        self.language_model = pwe.paligemma.model.language_model
        self.expert = pwe.gemma_expert.model

    # -------------------------------------------------------------- inputs and outputs

    def flat_inputs(self, batch, noise) -> tuple[tuple[str, ...], tuple[torch.Tensor, ...]]:
        """(names, tensors) of a pre-processed batch and the start noise: the images as
        lerobot's `_preprocess_images` prepares them ([-1, 1], on the device), their masks, the
        language tokens and their mask, the noise."""
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        images, image_masks = self.policy._preprocess_images(batch)
        names = (
            *(f"image {i}" for i in range(len(images))),
            *(f"image mask {i}" for i in range(len(images))),
            "language tokens",
            "language mask",
            "noise",
        )
        tensors = (
            *images,
            *image_masks,
            batch[OBS_LANGUAGE_TOKENS],
            batch[OBS_LANGUAGE_ATTENTION_MASK],
            noise,
        )
        return names, tensors

    def layer_inputs(self, outputs) -> dict[int, Pi05LayerInputs]:
        _, prefix_positions, prefix_mask, suffix_positions, suffix_mask, *hidden = outputs
        count = len(self.hooked_layers)
        prefix_hidden, suffix_hidden = hidden[:count], hidden[count:]
        return {
            layer: Pi05LayerInputs(
                prefix_hidden=prefix_hidden[i],
                prefix_position_ids=prefix_positions,
                prefix_attention_mask=prefix_mask,
                suffix_hidden=suffix_hidden[i],
                suffix_position_ids=suffix_positions,
                suffix_attention_mask=suffix_mask,
                denoising_steps=self.num_steps,
            )
            for i, layer in enumerate(self.hooked_layers)
        }

    # -------------------------------------------------------------- the computation

    def pin_kernels(self) -> None:
        """Both Gemma stacks' attention implementation set to this chunk's (lerobot's eager
        path sets them to "eager" at every call)."""
        for stack in (self.language_model, self.expert):
            if stack.config._attn_implementation != self.attention:
                stack.config._attn_implementation = self.attention

    def _mask_for(self, stack, mask):
        dtype = stack.layers[0].self_attn.q_proj.weight.dtype
        if self.attention != "sdpa" or mask.dtype == dtype:
            return mask
        return sdpa_mask(mask, dtype)

    @staticmethod
    def _stack_input(stack, embeddings):
        # PiGemmaModel.forward: bf16 if the first layer is
        if stack.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
            return embeddings.to(torch.bfloat16)
        return embeddings

    def prefix(self, *inputs):
        """The prefix pass: `flat_inputs` less the noise -> (the cache's keys and values, layer
        by layer, flat; prefix positions; prefix 4-D mask; suffix positions; suffix 4-D mask;
        the hooked layers' prefix attention inputs...)."""
        from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

        count = (len(inputs) - 2) // 2
        images, image_masks = inputs[:count], inputs[count : 2 * count]
        tokens, token_masks = inputs[2 * count :]
        pwe = self.model.paligemma_with_expert
        batch = tokens.shape[0]
        # ---- PI05Pytorch.embed_prefix
        embeddings, pads = [], []
        for image, image_mask in zip(images, image_masks, strict=True):
            embedding = pwe.embed_image(image)
            embeddings.append(embedding)
            pads.append(image_mask[:, None].expand(batch, embedding.shape[1]))
        embeddings.append(pwe.embed_language_tokens(tokens))
        pads.append(token_masks)
        prefix = torch.cat(embeddings, dim=1)
        prefix_pad = torch.cat(pads, dim=1)
        prefix_ar = torch.zeros_like(prefix_pad)
        # ---- sample_actions: the prefix pass fills the cache
        prefix_2d = make_att_2d_masks(prefix_pad, prefix_ar)
        prefix_positions = torch.cumsum(prefix_pad, dim=1) - 1
        prefix_mask = self._mask_for(self.language_model, prepare_attention_masks_4d(prefix_2d))
        lm = self.language_model
        hidden = self._stack_input(lm, prefix)
        rotary = lm.rotary_emb(hidden, prefix_positions)
        cache = _Cache()
        captured = {}
        last = len(lm.layers) - 1
        for index, layer in enumerate(lm.layers):
            hidden, normed = _decoder_layer(
                layer, hidden, prefix_mask, rotary, cache, None, attention_only=index == last
            )
            if index in self.hooked_layers:
                captured[index] = normed
        # ---- denoise_step's masks and positions (the same at every step)
        suffix_pad = torch.ones(batch, self.chunk_size, dtype=torch.bool, device=tokens.device)
        suffix_ar = self.suffix_ar.expand(batch, self.chunk_size)
        prefix_length = prefix_pad.shape[1]
        prefix_pad_2d = prefix_pad[:, None, :].expand(batch, self.chunk_size, prefix_length)
        suffix_2d = make_att_2d_masks(suffix_pad, suffix_ar)
        full_2d = torch.cat([prefix_pad_2d, suffix_2d], dim=2)
        offsets = torch.sum(prefix_pad, dim=-1)[:, None]
        suffix_positions = offsets + torch.cumsum(suffix_pad, dim=1) - 1
        suffix_mask = self._mask_for(self.expert, prepare_attention_masks_4d(full_2d))
        keys_values = [x for index in range(len(lm.layers)) for x in cache.layers[index]]
        return (
            tuple(keys_values),
            prefix_positions,
            prefix_mask,
            suffix_positions,
            suffix_mask,
            *(captured[i] for i in self.hooked_layers),
        )

    def step(self, x_t, time, keys_values, suffix_positions, suffix_mask):
        """One Euler step (denoise_step at `time`, a 0-d float32 tensor) -> (x_t + dt * v_t,
        the hooked layers' expert attention inputs...)."""
        from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

        model, config, expert = self.model, self.config, self.expert
        timestep = time.expand(x_t.shape[0])
        # PI05Pytorch.embed_suffix
        time_embedding = create_sinusoidal_pos_embedding(
            timestep,
            model.action_in_proj.out_features,
            min_period=config.min_period,
            max_period=config.max_period,
            device=timestep.device,
        ).type(dtype=timestep.dtype)
        action_embedding = model.action_in_proj(x_t)
        condition = model.time_mlp_in(time_embedding)
        condition = torch.nn.functional.silu(condition)
        condition = model.time_mlp_out(condition)
        condition = torch.nn.functional.silu(condition)
        # the expert pass (PiGemmaModel.forward, past_key_values = the prefix cache)
        hidden = self._stack_input(expert, action_embedding)
        rotary = expert.rotary_emb(hidden, suffix_positions)
        prefix = {i: keys_values[2 * i : 2 * i + 2] for i in range(len(keys_values) // 2)}
        cache = _Cache(prefix)
        captured = {}
        for index, layer in enumerate(expert.layers):
            hidden, normed = _decoder_layer(layer, hidden, suffix_mask, rotary, cache, condition)
            if index in self.hooked_layers:
                captured[index] = normed
        hidden, _ = expert.norm(hidden, condition)
        out = hidden[:, -self.chunk_size :].to(dtype=torch.float32)
        return (
            x_t + self.dt * model.action_out_proj(out),
            *(captured[i] for i in self.hooked_layers),
        )

    def run(self, prefix: Callable, step: Callable, *inputs):
        """The chunk from `flat_inputs`, through `prefix` and `step` (these methods, or their
        compiled forms); see the class docstring."""
        *observation, noise = inputs
        keys_values, *masks_and_positions = prefix(*observation)
        _, _, suffix_positions, suffix_mask = masks_and_positions[:4]
        x_t = noise
        for index in range(self.num_steps):
            x_t, *suffix_captured = step(
                x_t, self.times[index], keys_values, suffix_positions, suffix_mask
            )
        return (x_t, *masks_and_positions, *suffix_captured)

    def __call__(self, *inputs):
        return self.run(self.prefix, self.step, *inputs)

    def compiled(self, mode: str) -> Callable:
        """The chunk with the prefix pass and the step compiled apart (torch.compile `mode`):
        the step is traced once and run `num_steps` times, not unrolled into one graph (which
        would take about ten times as long to compile for the same kernels)."""
        return functools.partial(
            self.run, torch_compile(self.prefix, mode), torch_compile(self.step, mode)
        )


# ------------------------------------------------------------------ running it


class CompiledChunk:
    """A pi0.5 chunk (`StaticChunk`) run in `mode` (see the module docstring). `warm_up(batch,
    noise)` compiles / captures at that batch's shapes; then `__call__(batch, noise)` ->
    (normalised actions (B, chunk_size, action_dim), {layer: Pi05LayerInputs})."""

    def __init__(self, policy, *, mode: str, hooked_layers: Sequence[int], attention: str):
        self.static = StaticChunk(policy, hooked_layers, attention)
        self.mode = mode
        self.attention = attention
        self.action_dim = int(policy.config.output_features["action"].shape[0])
        self._captured = CapturedCall(
            self.static,
            mode,
            "the pi0.5 chunk",
            compiled=self.static.compiled,
            error=Pi05CompileError,
        )

    @property
    def warmup_s(self) -> float | None:
        return self._captured.warmup_s

    def warm_up(self, batch, noise) -> float:
        names, inputs = self.static.flat_inputs(batch, noise)
        self.static.policy.eval()
        self.static.pin_kernels()
        with torch.no_grad():
            return self._captured.warm_up(names, inputs)

    @torch.no_grad()
    def __call__(self, batch, noise):
        _, inputs = self.static.flat_inputs(batch, noise)
        self.static.policy.eval()
        self.static.pin_kernels()
        outputs = self._captured(inputs)
        actions = outputs[0][:, :, : self.action_dim]
        return actions, self.static.layer_inputs(outputs)


# ------------------------------------------------------------------ one head's grid


class CompiledGrid:
    """One (layer, head) grid of `camera`'s patches as `pi05_grid` computes it (action queries
    of the final denoising step, averaged, not renormalised; in the orientation the model saw),
    from a chunk's Pi05LayerInputs, run in `mode`. `model` is PaliGemmaWithExpertModel;
    `columns` (start, stop) the camera's key columns; `grid` (rows, cols). `warm_up(inputs)`
    compiles / captures at those inputs' shapes; `__call__(inputs)` -> (rows, cols) float32
    tensor on the model's device."""

    def __init__(self, model, layer: int, head: int, columns, grid, *, mode: str):
        from knows_drake.attention.extraction import _pi05_modules

        vlm, vlm_rotary, action, action_rotary = _pi05_modules(model, layer)
        heads = action.config.num_attention_heads
        self.kv_head = kv_head_of(head, heads, action.config.num_key_value_heads)
        self.layer, self.head = layer, head
        self.columns, self.grid = tuple(columns), tuple(grid)
        self.modules = (vlm, vlm_rotary, action, action_rotary)
        self.scale = getattr(action, "scaling", None) or action.head_dim**-0.5
        self.softcap = getattr(action, "attn_logit_softcapping", None)
        self._captured = CapturedCall(
            self._grid,
            mode,
            f"the pi0.5 grid of layer {layer} head {head}",
            error=Pi05CompileError,
        )

    @property
    def warmup_s(self) -> float | None:
        return self._captured.warmup_s

    @staticmethod
    def flat_inputs(inputs: Pi05LayerInputs):
        names = (
            "prefix hidden",
            "prefix positions",
            "suffix hidden",
            "suffix positions",
            "suffix mask",
        )
        tensors = (
            inputs.prefix_hidden,
            inputs.prefix_position_ids,
            inputs.suffix_hidden,
            inputs.suffix_position_ids,
            inputs.suffix_attention_mask,
        )
        return names, tensors

    def _grid(self, prefix_hidden, prefix_positions, suffix_hidden, suffix_positions, mask):
        vlm, vlm_rotary, action, action_rotary = self.modules
        _, prefix_keys = gemma_queries_keys(vlm, prefix_hidden, prefix_positions, vlm_rotary)
        queries, action_keys = gemma_queries_keys(
            action, suffix_hidden, suffix_positions, action_rotary
        )
        head, kv = self.head, self.kv_head
        queries = queries[:, head : head + 1]
        keys = torch.cat([prefix_keys, action_keys], dim=2)[:, kv : kv + 1]
        may_attend = mask[..., : keys.shape[2]] == 0  # the chunk's own 0 / large-negative mask
        probabilities = masked_attention_probabilities(
            queries, keys, may_attend, self.scale, logit_softcap=self.softcap
        )
        return (vision_grid(probabilities[0, 0], self.columns, self.grid),)

    def warm_up(self, inputs: Pi05LayerInputs) -> float:
        with torch.no_grad():
            return self._captured.warm_up(*self.flat_inputs(inputs))

    @torch.no_grad()
    def __call__(self, inputs: Pi05LayerInputs) -> torch.Tensor:
        return self._captured(self.flat_inputs(inputs)[1])[0]


__all__ = [
    "STATIC_MODES",
    "TORCH_COMPILE_MODES",
    "CompiledChunk",
    "CompiledGrid",
    "Pi05CompileError",
    "StaticChunk",
    "sdpa_mask",
]
