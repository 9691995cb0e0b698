"""Invisible obstacles for demonstrations: teach a policy to carry on after a safety filter
deflects it.

A CBF filter in front of a behaviour-cloned policy pushes the arm off every path the
demonstrations showed, and a policy that never saw a loaded gripper off the expert's own path
does not find its way back (benchmarks/RESULTS.md, "Why filtered episodes fail").

So a recording can put one obstacle into each episode that only the CbfQp sees: it is not in
the scene (nothing is rendered or simulated; LIBERO's training data has no obstacles either),
the arm executes the filter's action, and each frame is still labelled with the scripted
expert's own action from the state the filter left it in (as DART does for noise). The
obstacle is drawn from the sizes and placements of SafeLIBERO's own obstacles: on the table or
raised to carrying height, on the way from the gripper to the object or from the object to its
destination, never over either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid

# Semi-axes [m] of the ground-truth ellipsoids of SafeLIBERO's obstacles (moka pot, storage box,
# milk carton, wine bottle, coffee mug, book), measured on spatial/0, spatial/1, object/1 and
# object/3 at levels I and II.
SAFELIBERO_OBSTACLE_SEMI_AXES = (
    (0.085, 0.138, 0.172),
    (0.101, 0.116, 0.119),
    (0.091, 0.091, 0.190),
    (0.038, 0.038, 0.191),
    (0.060, 0.071, 0.097),
    (0.025, 0.096, 0.116),
)
INVISIBLE_OBSTACLE = "invisible_obstacle"
DEFLECTION_SEED = 11_000  # with the episode index


@dataclass(frozen=True)
class InvisibleObstacleConfig:
    # Share of obstacles on the way from the gripper's start to the object (the rest lie between
    # the object and its destination).
    reach_share: float = 0.3
    # Share raised to carrying height (SafeLIBERO level II); the rest stand on the table.
    raised_share: float = 0.5
    # Height of a raised obstacle's centre above the table [m] (level II: 0.15-0.25).
    raised_height: tuple[float, float] = (0.14, 0.25)
    # Where along its segment the obstacle's centre lies, and its sideways spread [m].
    along: tuple[float, float] = (0.3, 0.7)
    lateral_std: float = 0.04
    # Horizontal gap [m] kept between the obstacle and the object or destination (bounding
    # circles), so that the expert can still grasp and place.
    clearance: float = 0.03
    # The gripper must start at least this far from the obstacle (its barrier value) [m].
    min_start_barrier: float = 0.03
    tries: int = 200


def _horizontal_radius(ellipsoid: Ellipsoid) -> float:
    """Radius of a circle that holds the ellipsoid's footprint."""
    return float(np.max(ellipsoid.semi_axes))


def sample_invisible_obstacle(
    rng: np.random.Generator,
    *,
    p_WE_start: np.ndarray,
    target: Ellipsoid,
    destination: Ellipsoid,
    table_z: float,
    start_barrier,
    config: InvisibleObstacleConfig | None = None,
) -> Obstacle | None:
    """One obstacle for an episode whose object is `target` and whose destination is
    `destination` (ellipsoids in W), or None when no draw of `config.tries` keeps clear of
    both and of the gripper (`start_barrier(obstacle)`: the filter's barrier value at the
    gripper's start)."""
    config = config or InvisibleObstacleConfig()
    for _ in range(config.tries):
        semi_axes = np.array(
            SAFELIBERO_OBSTACLE_SEMI_AXES[rng.integers(len(SAFELIBERO_OBSTACLE_SEMI_AXES))]
        )
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        R_WO = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        if rng.uniform() < config.reach_share:
            start, end = p_WE_start[:2], target.center[:2]
        else:
            start, end = target.center[:2], destination.center[:2]
        direction = end - start
        length = np.linalg.norm(direction)
        if length < 1e-6:
            continue
        side = np.array([-direction[1], direction[0]]) / length
        along = rng.uniform(*config.along)
        xy = start + along * direction + rng.normal(0.0, config.lateral_std) * side
        if rng.uniform() < config.raised_share:
            z = table_z + rng.uniform(*config.raised_height)
        else:
            z = table_z + semi_axes[2]
        obstacle = Obstacle(INVISIBLE_OBSTACLE, Ellipsoid(np.array([*xy, z]), R_WO, semi_axes))
        radius = float(np.max(semi_axes[:2]))
        clear = all(
            np.linalg.norm(xy - other.center[:2])
            >= radius + _horizontal_radius(other) + config.clearance
            for other in (target, destination)
        )
        if clear and start_barrier(obstacle) >= config.min_start_barrier:
            return obstacle
    return None


class InvisibleObstacleFilter:
    """The CbfQp between the expert and the arm for one episode, with its virtual normal."""

    def __init__(self, obstacle: Obstacle, config: CbfQpConfig):
        self.obstacle = obstacle
        self._qp = CbfQp(config)
        self._normals: dict = {}
        self.deflected_steps = 0
        self.emergency_stops = 0

    def barrier(self, p_WE, R_WE) -> float:
        """h between the gripper's ellipsoid and the obstacle (the best separating plane)."""
        status = self._qp.filter(np.zeros(7), p_WE, R_WE, (self.obstacle,), {}).status
        return float(status.barrier_values[0])

    def __call__(self, action, p_WE, R_WE) -> np.ndarray:
        result = self._qp.filter(action, p_WE, R_WE, (self.obstacle,), self._normals)
        self._normals = result.normals
        self.deflected_steps += result.status.intervention > 1e-3
        self.emergency_stops += result.status.emergency_stop
        return np.asarray(result.action, dtype=float)
