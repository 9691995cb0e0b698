"""The policy interface shared by the house VLA and pi0.5: observations in, action chunks out.

A chunk carries, beside its actions, what the attention extractor needs: the inputs of the
hooked layer(s) of the forward pass that produced it (so that one head's action-query x
vision-key attention can be recomputed afterwards, with the fused forward pass untouched), and
where the vision tokens and action queries sit in the sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from knows_drake.values import ACTION_SIZE

STATE_SIZE = 8  # LIBERO proprioception: end-effector position (3), axis-angle (3), fingers (2)


@dataclass(frozen=True, eq=False)
class Observation:
    """What a policy sees at one control step (images upright, uint8 RGB)."""

    agentview_rgb: np.ndarray  # (H, W, 3)
    wrist_rgb: np.ndarray  # (H, W, 3)
    state: np.ndarray  # (STATE_SIZE,)
    instruction: str

    def __post_init__(self):
        for name in ("agentview_rgb", "wrist_rgb"):
            image = np.asarray(getattr(self, name))
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"{name} must be (H, W, 3) uint8, got {image.dtype} {image.shape}")
        state = np.asarray(self.state, dtype=np.float32).reshape(-1)
        if state.shape != (STATE_SIZE,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be {STATE_SIZE} finite numbers, got {state.tolist()}")
        object.__setattr__(self, "state", state)


@dataclass(frozen=True, eq=False)
class TokenLayout:
    """Where the token groups sit in the model's sequence (index ranges, end exclusive)."""

    vision: Mapping[str, tuple[int, int]]  # camera -> (start, stop), row-major patch grid
    grid: Mapping[str, tuple[int, int]]  # camera -> (rows, columns) of its patch grid
    action_queries: tuple[int, int]


@dataclass(frozen=True, eq=False)
class ActionChunk:
    """H actions (normalised LIBERO delta actions, (H, 7)) and the extraction context."""

    actions: np.ndarray
    layer_inputs: Mapping[int, Any] = field(default_factory=dict)  # hooked layer -> its input
    layout: TokenLayout | None = None

    def __post_init__(self):
        actions = np.asarray(self.actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != ACTION_SIZE:
            raise ValueError(f"actions must be (H, {ACTION_SIZE}), got {actions.shape}")
        actions.flags.writeable = False
        object.__setattr__(self, "actions", actions)


@runtime_checkable
class Policy(Protocol):
    """reset() at each episode start; infer() one chunk of `chunk_length` actions from an
    observation.

    attention_reader() is the backend's own way to read its attention, so that callers need no
    switch over backends. It is optional in what it can do: a backend that cannot read the
    unit asked for (none selected, a layer not hooked, no attention at all) raises ValueError
    saying why."""

    chunk_length: int

    def reset(self) -> None: ...

    def infer(self, observation: Observation) -> ActionChunk: ...

    def attention_reader(
        self, layer: int | None = None, head: int | None = None, camera: str = "agentview"
    ) -> Callable[[ActionChunk, str], np.ndarray]:
        """`(chunk, instruction) -> (rows, cols) grid` of `camera`'s patches (upright image
        orientation): the attention of query head `head` of `layer` from the action queries,
        for a chunk this policy inferred for `instruction`. None: the backend's default unit,
        if it has one."""
        ...
