"""Receding-horizon execution of action chunks, and the observation a policy sees in LIBERO.

A VLA predicts H actions at a time; executing the first N of them and then asking again (openpi
runs pi0.5 with 5 of 10) trades reactivity for fewer forward passes. `ChunkExecutor` is that
loop, framework-free; systems/vla_policy.py is the same loop as a Drake block.
`TemporalEnsembleExecutor` is ACT's alternative (Zhao et al. 2023): infer at every step and
apply a weighted mean of every live chunk's prediction for this step.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from pydrake.math import RotationMatrix

from knows_drake.policies.interface import ActionChunk, Observation, Policy


def proprio_state(X_WE: np.ndarray, fingers) -> np.ndarray:
    """LIBERO's 8-D proprioception from a 4x4 pose and the two finger joint positions:
    [p_WE (3), axis-angle of R_WE (3), fingers (2)]."""
    X_WE = np.asarray(X_WE, dtype=float)
    angle_axis = RotationMatrix(X_WE[:3, :3]).ToAngleAxis()
    return np.concatenate(
        [X_WE[:3, 3], angle_axis.axis() * angle_axis.angle(), np.asarray(fingers, float)]
    ).astype(np.float32)


def check_actions_per_chunk(actions_per_chunk: int, chunk_length: int) -> int:
    if not 1 <= actions_per_chunk <= chunk_length:
        raise ValueError(
            f"actions_per_chunk must lie in 1..{chunk_length} (the policy's chunk length), "
            f"got {actions_per_chunk}"
        )
    return actions_per_chunk


class ChunkExecutor:
    """Executes the first `actions_per_chunk` actions of each chunk, then infers a new one."""

    def __init__(self, policy: Policy, actions_per_chunk: int):
        self.policy = policy
        self.actions_per_chunk = check_actions_per_chunk(actions_per_chunk, policy.chunk_length)
        self.reset()

    def reset(self) -> None:
        self.policy.reset()
        self._chunk: ActionChunk | None = None
        self._index = 0
        self.inferences = 0

    def act(self, observation: Observation) -> tuple[np.ndarray, ActionChunk | None]:
        """(the action to apply now, the chunk if one was inferred at this step else None)."""
        fresh = None
        if self._chunk is None or self._index >= self.actions_per_chunk:
            fresh = self._chunk = self.policy.infer(observation)
            self._index = 0
            self.inferences += 1
        action = self._chunk.actions[self._index]
        self._index += 1
        return np.array(action), fresh


class TemporalEnsembleExecutor:
    """Infers a chunk at every step and applies the weighted mean of the predictions that the
    last H chunks made for this step, the oldest weighted most (weight exp(-decay * i), i = 0
    for the oldest, as in ACT). The gripper (the last action entry) takes the sign of its
    weighted mean, since a half-closed command is none of the two the policy was taught."""

    actions_per_chunk = 1  # a fresh chunk at every step

    def __init__(self, policy: Policy, decay: float = 0.01):
        if not decay >= 0.0:
            raise ValueError(f"decay must be non-negative, got {decay}")
        self.policy = policy
        self.decay = float(decay)
        self.reset()

    def reset(self) -> None:
        self.policy.reset()
        self._chunks: deque[np.ndarray] = deque(maxlen=self.policy.chunk_length)
        self.inferences = 0

    def act(self, observation: Observation) -> tuple[np.ndarray, ActionChunk]:
        """(the action to apply now, the chunk inferred at this step)."""
        fresh = self.policy.infer(observation)
        self.inferences += 1
        self._chunks.append(np.asarray(fresh.actions, dtype=float))
        # The chunk inferred k steps ago predicted this step at index k (oldest first).
        ages = range(len(self._chunks) - 1, -1, -1)
        predictions = np.stack([c[k] for c, k in zip(self._chunks, ages, strict=True)])
        weights = np.exp(-self.decay * np.arange(len(predictions)))
        action = weights @ predictions / weights.sum()
        if action[-1] != 0.0:
            action[-1] = np.sign(action[-1])
        return action, fresh
