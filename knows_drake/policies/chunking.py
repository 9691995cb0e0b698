"""Receding-horizon execution of action chunks, and the observation a policy sees in LIBERO.

A VLA predicts H actions at a time; executing the first N of them and then asking again (openpi
runs pi0.5 with 5 of 10) trades reactivity for fewer forward passes. `ChunkExecutor` is that
loop, framework-free; systems/vla_policy.py is the same loop as a Drake block.
"""

from __future__ import annotations

import numpy as np

from knows_drake.policies.interface import ActionChunk, Observation, Policy


def proprio_state(X_WE: np.ndarray, fingers) -> np.ndarray:
    """LIBERO's 8-D proprioception from a 4x4 pose and the two finger joint positions:
    [p_WE (3), axis-angle of R_WE (3), fingers (2)]."""
    from pydrake.math import RotationMatrix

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
