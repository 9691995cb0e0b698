"""Which role each object plays for the filter in one tick, and the colours that show it."""

from __future__ import annotations

from collections.abc import Iterable

ROLES = ("target", "destination", "obstacle", "spared")
# RGBA in [0, 1]: Meshcat materials and video overlays share them.
ROLE_RGBA = {
    "target": (0.15, 0.75, 0.25, 0.55),
    "destination": (0.2, 0.45, 0.95, 0.45),
    "obstacle": (0.9, 0.2, 0.15, 0.4),
    "spared": (0.6, 0.6, 0.6, 0.3),
}


def object_roles(
    labels: Iterable[str],
    obstacle_names: Iterable[str],
    target: str | None = None,
    destination: str | None = None,
) -> dict[str, str]:
    """label -> role, first match wins: "obstacle" (the filter avoids it), "target" (the named
    target: KNOWS' estimate, or the task's target object), "destination", else "spared" (tracked
    but left out of the filter)."""
    obstacles = set(obstacle_names)
    roles = {}
    for label in labels:
        if label in obstacles:
            roles[label] = "obstacle"
        elif label == target:
            roles[label] = "target"
        elif label == destination:
            roles[label] = "destination"
        else:
            roles[label] = "spared"
    return roles
