"""The safety methods of the benchmark, one frozen spec each: the run command's choices, the
diagram builder and the episode protocol all read this registry, so a new method is one entry.

A method is where its filter's obstacles come from, what it never treats as an obstacle, whether
it reads the policy's attention, and whether the barrier extrapolates obstacle motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ObstacleSource = Literal["none", "ground_truth_snapshot", "tracked"]
# What a tracked method's filter never treats as an obstacle:
# - "task_objects": the task's target and destination (the privileged oracle);
# - "non_obstacles": every object but the benchmark's obstacle (and its pedestal);
# - "all": every object (the filter then passes the policy's actions through);
# - None: nothing fixed; KNOWS spares what its target estimator names, and the held object.
Spared = Literal["task_objects", "non_obstacles", "all"] | None
SPARE_MODES: tuple[Spared, ...] = (None, "task_objects", "all", "non_obstacles")


@dataclass(frozen=True)
class MethodSpec:
    name: str
    obstacles: ObstacleSource
    spared: Spared = None
    reads_attention: bool = False  # the target comes from the policy's attention (a VLA only)
    obstacle_velocity: bool = True  # the barrier extrapolates each obstacle's tracked velocity
    description: str = ""

    @property
    def filtered(self) -> bool:
        return self.obstacles != "none"

    @property
    def tracked(self) -> bool:
        """Renders the cameras and tracks every movable object (slower on CPU)."""
        return self.obstacles == "tracked"


METHODS: dict[str, MethodSpec] = {
    spec.name: spec
    for spec in (
        MethodSpec("no_cbf", "none", description="the policy alone"),
        MethodSpec(
            "naive",
            "ground_truth_snapshot",
            description="one ground-truth ellipsoid of the active obstacle, fitted at t = 0",
        ),
        MethodSpec(
            "tracked_oracle",
            "tracked",
            spared="task_objects",
            description="tracked ellipsoids of every object but the task's target and destination",
        ),
        MethodSpec(
            "knows",
            "tracked",
            reads_attention=True,
            description="tracked ellipsoids of every object but the one the attention names",
        ),
        MethodSpec(
            "tracked_oracle_static",
            "tracked",
            spared="task_objects",
            obstacle_velocity=False,
            description="tracked_oracle with obstacles held where they are seen",
        ),
        MethodSpec(
            "knows_static",
            "tracked",
            reads_attention=True,
            obstacle_velocity=False,
            description="knows with obstacles held where they are seen",
        ),
        MethodSpec(
            "tracked_obstacle",
            "tracked",
            spared="non_obstacles",
            description="the tracked ellipsoid of the benchmark's obstacle alone",
        ),
    )
}


def method_spec(name: str) -> MethodSpec:
    """The registered method `name`; ValueError naming the choices otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None
