"""The house VLA's chunk and one-head attention grid at static shapes: compiled (torch.compile)
or captured in one CUDA graph, with the layer inputs that attention extraction reads as explicit
outputs instead of hooks.

On a GPU the eager chunk is a few hundred small kernels (4 layers of norms, projections, RoPE,
attention and MLP), so its time is mostly the host launching them; one CUDA graph replays them
in one launch. `HouseChunk` is HouseVla.forward as a function of tensors: (agent-view image,
wrist image, word ids, state) -> (actions, the inputs of the hooked layers), the same modules in
the same order; `HouseGrid` is `extract_grid` for one (layer, head, camera) as a function of
(that layer's input, word ids), without its host-side validity checks (a graph cannot hold
them; the policy checks the chunk's layout before it calls). Both run through
`CapturedCall`: any mode of COMPILE_MODES but "none", a call at other shapes refused with
CompiledCallError. Both run in inference mode, as HouseVlaPolicy.infer does (a compiled graph's
guards tell inference tensors from others, so warm-up and calls must agree).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from knows_drake.attention.extraction import (
    house_queries_keys,
    kv_head_of,
    masked_attention_probabilities,
    vision_grid,
)
from knows_drake.policies.compiled_calls import CapturedCall

if TYPE_CHECKING:
    from knows_drake.policies.house_vla import HouseVla

INPUT_NAMES = ("agent-view image", "wrist image", "word ids", "state")


class HouseChunk:
    """A house-VLA chunk in `mode`: `warm_up(inputs)` compiles / captures at those inputs'
    shapes (the four tensors of INPUT_NAMES, batch 1); `__call__(inputs)` -> (actions (1, H,
    7), {layer: its input (1, L, width)}) for `hooked_layers`."""

    def __init__(self, model: HouseVla, *, mode: str, hooked_layers: Sequence[int]):
        self.model = model
        self.hooked_layers = tuple(hooked_layers)
        self._captured = CapturedCall(self._chunk, mode, "the house-VLA chunk")

    @property
    def warmup_s(self) -> float | None:
        return self._captured.warmup_s

    def _chunk(self, agentview, wrist, word_ids, state):
        actions, layer_inputs = self.model.forward_with_layer_inputs(
            agentview, wrist, word_ids, state, self.hooked_layers
        )
        return (actions, *layer_inputs)

    @torch.inference_mode()
    def warm_up(self, inputs: Sequence[torch.Tensor]) -> float:
        return self._captured.warm_up(INPUT_NAMES, inputs)

    @torch.inference_mode()
    def __call__(self, inputs: Sequence[torch.Tensor]):
        actions, *layer_inputs = self._captured(inputs)
        return actions, dict(zip(self.hooked_layers, layer_inputs, strict=True))


class HouseGrid:
    """One (layer, head) grid of `camera`'s patches as `extract_grid` computes it (action
    queries' attention to the camera's patches, averaged over the queries, not renormalised; in
    the orientation the model saw), from that layer's input and the instruction's word ids, run
    in `mode`. `__call__(hidden, word_ids)` -> (rows, cols) float32 tensor on the model's
    device."""

    def __init__(self, model: HouseVla, layer: int, head: int, camera: str, *, mode: str):
        config = model.config
        self.model, self.layer, self.head, self.camera = model, layer, head, camera
        self.kv_head = kv_head_of(head, config.heads, config.kv_heads)
        agentview, wrist = config.grid("agentview") ** 2, config.grid("wrist") ** 2
        self.columns = {"agentview": (0, agentview), "wrist": (agentview, agentview + wrist)}[
            camera
        ]
        self.grid = (config.grid(camera),) * 2
        self.queries = (config.prefix_length, config.prefix_length + config.chunk)
        self._captured = CapturedCall(
            self._grid, mode, f"the house-VLA grid of layer {layer} head {head} ({camera})"
        )

    @property
    def warmup_s(self) -> float | None:
        return self._captured.warmup_s

    def _grid(self, hidden, word_ids):
        queries, keys = house_queries_keys(self.model, hidden, self.layer)
        start, stop = self.queries
        probabilities = masked_attention_probabilities(
            queries[self.head, start:stop],
            keys[self.kv_head],
            self.model.attention_mask(word_ids)[0, 0, start:stop],
            1.0 / math.sqrt(self.model.config.head_dim),
        )
        return (vision_grid(probabilities, self.columns, self.grid),)

    @torch.inference_mode()
    def warm_up(self, hidden: torch.Tensor, word_ids: torch.Tensor) -> float:
        return self._captured.warm_up(("layer input", "word ids"), (hidden, word_ids))

    @torch.inference_mode()
    def __call__(self, hidden: torch.Tensor, word_ids: torch.Tensor) -> torch.Tensor:
        return self._captured((hidden, word_ids))[0]


__all__ = ["INPUT_NAMES", "HouseChunk", "HouseGrid"]
