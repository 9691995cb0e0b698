"""End-effector delta actions and their physical units.

LIBERO's operational-space controller takes a 7-D action in [-1, 1]^7: three position deltas
scaled to +-0.05 m, three axis-angle rotation deltas scaled to +-0.5 rad (world frame), and a
gripper command (-1 open, +1 close).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knows_drake.values import ACTION_SIZE, GRIPPER_INDEX


@dataclass(frozen=True)
class OscActionScaling:
    """Maps normalised actions to physical per-step deltas and back."""

    max_translation: float = 0.05  # metres per control step for a unit action
    max_rotation: float = 0.5  # radians per control step for a unit action

    def to_physical(self, action) -> tuple[np.ndarray, np.ndarray, float]:
        """Returns (delta_p_W [m], delta_theta_W [rad], gripper command)."""
        action = np.asarray(action, dtype=float)
        return (
            action[0:3] * self.max_translation,
            action[3:6] * self.max_rotation,
            float(action[GRIPPER_INDEX]),
        )

    def to_normalized(self, delta_p, delta_theta, gripper: float) -> np.ndarray:
        action = np.empty(ACTION_SIZE)
        action[0:3] = np.asarray(delta_p, dtype=float) / self.max_translation
        action[3:6] = np.asarray(delta_theta, dtype=float) / self.max_rotation
        action[GRIPPER_INDEX] = gripper
        return action


def emergency_stop_action(nominal_action) -> np.ndarray:
    """Zero translation and rotation; the gripper keeps the nominal command (0 if unusable)."""
    action = np.zeros(ACTION_SIZE)
    nominal_action = np.asarray(nominal_action, dtype=float).reshape(-1)
    if nominal_action.shape == (ACTION_SIZE,) and np.isfinite(nominal_action[GRIPPER_INDEX]):
        action[GRIPPER_INDEX] = np.clip(nominal_action[GRIPPER_INDEX], -1.0, 1.0)
    return action


def added_rotation(delta_theta, delta_theta_nominal) -> float:
    """The rotation in a filtered step that the policy did not ask for [same unit as the
    inputs]: |dtheta - s dtheta_nominal| with s in [0, 1] the best scaling of the policy's
    rotation (slowing the policy's own rotation adds none)."""
    delta_theta = np.asarray(delta_theta, dtype=float)
    delta_theta_nominal = np.asarray(delta_theta_nominal, dtype=float)
    nominal_sq = float(delta_theta_nominal @ delta_theta_nominal)
    s = (
        0.0
        if nominal_sq < 1e-18
        else float(np.clip(delta_theta @ delta_theta_nominal / nominal_sq, 0.0, 1.0))
    )
    return float(np.linalg.norm(delta_theta - s * delta_theta_nominal))
