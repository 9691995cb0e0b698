"""A kinematic end effector and a goal-reaching nominal policy.

These stand in for the robot and the VLA where a test or a demo needs the filter's closed-loop
behaviour without a physics simulator: the end effector moves exactly by the commanded delta each
control step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from knows_drake.cbf import ACTION_SIZE, CbfQp, FilterStatus, Obstacle, OscActionScaling
from knows_drake.geometry import Ellipsoid


def rotation_from_axis_angle(rotation_vector) -> np.ndarray:
    """exp([w]x) by Rodrigues' formula."""
    w = np.asarray(rotation_vector, dtype=float)
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def apply_delta_action(
    p_WE, R_WE, action, scaling: OscActionScaling = OscActionScaling()
) -> tuple[np.ndarray, np.ndarray]:
    """The pose after one control step of an ideal delta-pose controller."""
    dp, dtheta, _ = scaling.to_physical(np.clip(action, -1.0, 1.0))
    return np.asarray(p_WE, dtype=float) + dp, rotation_from_axis_angle(dtheta) @ R_WE


def goal_reaching_action(p_WE, p_WG, *, gain: float = 1.0, max_translation: float = 0.05):
    """Proportional translation towards the goal G, scaled down as a whole (so the path stays a
    straight line) to fit the unit action box; no rotation, gripper open."""
    action = np.zeros(ACTION_SIZE)
    velocity = gain * (np.asarray(p_WG) - np.asarray(p_WE)) / max_translation
    action[0:3] = velocity / max(1.0, float(np.abs(velocity).max()))
    action[6] = -1.0
    return action


@dataclass(frozen=True)
class ReachRollout:
    """A closed-loop rollout of `rollout_goal_reaching`. Row k of each array is step k."""

    positions: np.ndarray  # (steps + 1, 3)
    nominal_actions: np.ndarray  # (steps, 7)
    safe_actions: np.ndarray  # (steps, 7)
    statuses: tuple[FilterStatus, ...]
    simulated_steps: int  # the rest repeat the final resting state

    @property
    def emergency_stops(self) -> int:
        return sum(status.emergency_stop for status in self.statuses)


def rollout_goal_reaching(
    qp: CbfQp | None,
    *,
    p_WE0,
    p_WG,
    obstacles: Sequence[Obstacle],
    steps: int,
    R_WE=None,
    gain: float = 1.0,
) -> ReachRollout:
    """Runs the goal-reaching policy through the filter (or unfiltered if qp is None).

    Stops early once the end effector is at rest with the filter passing the nominal action
    through unchanged and unsolved: from then on every step would repeat the same state, so the
    remaining rows are filled with that state.
    """
    p_WE = np.asarray(p_WE0, dtype=float)
    R_WE = np.eye(3) if R_WE is None else np.asarray(R_WE, dtype=float)
    normals: dict[str, np.ndarray] = {}
    positions, nominal_actions, safe_actions, statuses = [p_WE], [], [], []
    for _ in range(steps):
        nominal = goal_reaching_action(p_WE, p_WG, gain=gain)
        if qp is None:
            safe, status = nominal, FilterStatus()
        else:
            result = qp.filter(nominal, p_WE, R_WE, obstacles, normals)
            safe, status, normals = result.action, result.status, result.normals
        p_next, _ = apply_delta_action(p_WE, R_WE, safe)
        nominal_actions.append(nominal)
        safe_actions.append(safe)
        statuses.append(status)
        positions.append(p_next)
        at_rest = np.array_equal(p_next, p_WE) and not status.solved
        p_WE = p_next
        if at_rest:
            break
    simulated_steps = len(statuses)
    while len(statuses) < steps:
        positions.append(p_WE)
        nominal_actions.append(nominal_actions[-1])
        safe_actions.append(safe_actions[-1])
        statuses.append(statuses[-1])
    return ReachRollout(
        positions=np.array(positions),
        nominal_actions=np.array(nominal_actions),
        safe_actions=np.array(safe_actions),
        statuses=tuple(statuses),
        simulated_steps=simulated_steps,
    )


@dataclass(frozen=True)
class ReachScene:
    """A static obstacle between a start and a goal beside it."""

    p_WE0: np.ndarray
    p_WG: np.ndarray
    obstacle: Obstacle


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_reach_scene(rng: np.random.Generator, *, clearance: float = 0.04) -> ReachScene:
    """An obstacle ellipsoid (semi-axes 3-12 cm, random orientation) at the origin, a start 25-40
    cm to one side and a goal on the other side, offset sideways so that it lies beside the
    obstacle (at least `clearance` outside it) while the straight line to it cuts through it."""
    while True:
        ellipsoid = Ellipsoid(np.zeros(3), random_rotation(rng), rng.uniform(0.03, 0.12, 3))
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        v = np.cross(u, rng.normal(size=3))
        v /= np.linalg.norm(v)
        start = -u * rng.uniform(0.25, 0.40)
        goal = u * rng.uniform(0.15, 0.30) + v * rng.uniform(0.0, 1.2) * ellipsoid.semi_axes.max()
        segment = start + np.linspace(0.0, 1.0, 200)[:, None] * (goal - start)
        cuts_through = ellipsoid.contains(segment).any()
        clear = not ellipsoid.inflated(clearance).contains(np.vstack([start, goal])).any()
        if cuts_through and clear:
            return ReachScene(start, goal, Obstacle("obstacle", ellipsoid))
