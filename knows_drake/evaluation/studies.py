"""The logic of the one-off studies in benchmarks/studies/ that tests check: where a policy lets
go of the object it carries (release_points.py), and the antipodal axis-angle state that asks
whether a policy reads the gripper's rotation or its vector's sign (state_representation.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

# Release points (release_points.py).

OPEN = -0.5  # a gripper command below this opens the gripper (normalised)
CARRIED_M = 0.03  # the object counts as carried this far above where it rested at t = 0
PREMATURE_M = 0.10  # a release this far (horizontally) from the destination is premature


def release_point(log) -> dict:
    """From per-step (step, gripper command, p_WE, p_W of the destination, the object's height
    above its resting height at t = 0): the first step at which the policy opens the gripper
    while it carries the object, and the horizontal end-effector-to-destination distance then
    (None where it never does: still carrying, never lifted, or only after a failed grasp), and
    whether it lifted the object at all."""
    lifted = any(lift > CARRIED_M for *_, lift in log)
    for step, gripper, p_WE, p_WD, lift in log:
        if gripper < OPEN and lift > CARRIED_M:
            distance = float(np.linalg.norm(np.asarray(p_WE)[:2] - np.asarray(p_WD)[:2]))
            return dict(
                lifted=lifted,
                release_step=step,
                release_distance_m=distance,
                premature_release=distance > PREMATURE_M,
            )
    return dict(lifted=lifted, release_step=None, release_distance_m=None, premature_release=False)


def summary(rows: list[dict]) -> str:
    """Per cell and method: episodes, successes, lifted, let go while carrying, premature
    releases and the median release distance, as a markdown table."""
    lines = [
        "| cell | method | episodes | success | lifted | let go while carrying | premature "
        "| median release distance [m] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups: dict = {}
    for row in rows:
        cell = f"{row['suite']}/{row['task']}/{row['level']}"
        groups.setdefault((cell, row["method"]), []).append(row)
    for (cell, method), group in sorted(groups.items()):
        distances = [r["release_distance_m"] for r in group if r["release_distance_m"] is not None]
        median = f"{np.median(distances):.2f}" if distances else "-"
        counts = [
            len(group),
            sum(r["success"] for r in group),
            sum(r.get("lifted", False) for r in group),  # rows written before 'lifted': False
            len(distances),
            sum(r["premature_release"] for r in group),
        ]
        lines.append(f"| {cell} | {method} | {' | '.join(map(str, counts))} | {median} |")
    return "\n".join(lines)


# State representation (state_representation.py).


def antipode(rotvec: np.ndarray) -> np.ndarray:
    """The other axis-angle vector of the same rotation (for angles in (0, 2 pi))."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec)
    if angle < 1e-9:
        return rotvec.copy()
    return -rotvec / angle * (2.0 * np.pi - angle)


class AntipodalState:
    """Wraps a Policy: every observation's orientation is replaced by its antipode."""

    def __init__(self, policy):
        self._policy = policy

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def infer(self, observation):
        state = np.array(observation.state, dtype=float)
        state[3:6] = antipode(state[3:6])
        return self._policy.infer(dataclasses.replace(observation, state=state))
