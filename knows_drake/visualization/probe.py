"""Reads what the safety filter saw and did at one tick from a SafeLIBERO diagram's Context."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knows_drake.cbf import FilterStatus
from knows_drake.geometry import Ellipsoid

# (subsystem, output port) per quantity, in the order tried: SafeLIBERO's subsystem names.
SOURCES = {
    "X_WE": (("scene", "X_WE"),),
    "ee_shape": (("end_effector_shape", "ee_shape"),),
    "nominal_action": (("policy", "action"),),
    "safe_action": (("cbf_qp_filter", "safe_action"),),
    "filter_status": (("cbf_qp_filter", "status"),),
    "obstacles": (("tracked_obstacles", "obstacles"), ("obstacles", "obstacles")),
    "tracked_objects": (("ellipsoid_tracker", "tracked_objects"),),
    "target_estimate": (("target_estimator", "target_estimate"),),
    "attention": (("attention_extractor", "attention"),),
    "object_poses": (("scene", "object_poses"),),
    "robot_body": (("robot_body", "robot_body"), ("robot_body_source", "robot_body")),
}


def find_sources(system_lookup, names=None) -> dict[str, tuple[str, str]]:
    """quantity -> (subsystem, output port) for what `system_lookup` (a DiagramBuilder or a
    Diagram) holds; `names` restricts the quantities."""
    sources = {}
    for quantity, candidates in SOURCES.items():
        if names is not None and quantity not in names:
            continue
        for system_name, output in candidates:
            if system_lookup.HasSubsystemNamed(system_name):
                system = system_lookup.GetSubsystemByName(system_name)
                if system.HasOutputPort(output):
                    sources[quantity] = (system_name, output)
                    break
    return sources


@dataclass(frozen=True, eq=False)
class FilterView:
    """One tick as the filter saw it (None / empty where the method has no such part)."""

    time: float
    X_WE: object  # RigidTransform
    ee_shape: np.ndarray | None
    nominal_action: np.ndarray | None
    safe_action: np.ndarray | None
    filter_status: FilterStatus
    obstacles: tuple  # of knows_drake.cbf.Obstacle
    tracked_objects: tuple  # of knows_drake.perception.TrackedObject
    target_estimate: object  # knows_drake.attention.target.TargetEstimate | None
    attention: object  # an AttentionFrame (its .grid) | None
    object_poses: object = None  # mapping name -> RigidTransform | None
    robot_body: object = None  # knows_drake.values.RobotBody (its parts) | None

    def ellipsoids(self) -> dict[str, Ellipsoid]:
        """Every object ellipsoid of this tick: the tracks, and the filter's obstacles (the
        naive snapshot has no track)."""
        out = {t.label: t.ellipsoid for t in self.tracked_objects if t.ellipsoid is not None}
        out.update((o.name, o.ellipsoid) for o in self.obstacles)
        return out


def filter_config_of(system_lookup):
    """The CbfQpFilter's configuration (a CbfQpConfig), if the diagram has a filter."""
    if system_lookup.HasSubsystemNamed("cbf_qp_filter"):
        return system_lookup.GetSubsystemByName("cbf_qp_filter").qp.config
    return None


class DiagramProbe:
    """Evaluates a built SafeLIBERO diagram's output ports at the root Context's tick.

    Read at the runner's on_step, the values are those the filter used (or will use, in the
    update at this same tick): evaluating them costs nothing extra, Drake caches them.
    """

    def __init__(self, diagram, names=None):
        self._diagram = diagram
        self._ports = {
            quantity: (diagram.GetSubsystemByName(system), output)
            for quantity, (system, output) in find_sources(diagram, names).items()
        }

    @property
    def quantities(self) -> tuple[str, ...]:
        return tuple(self._ports)

    def read(self, root_context) -> FilterView:
        values = {}
        for quantity, (system, output) in self._ports.items():
            context = system.GetMyContextFromRoot(root_context)
            port = system.GetOutputPort(output)
            values[quantity] = port.Eval(context)
        return FilterView(
            time=root_context.get_time(),
            X_WE=values.get("X_WE"),
            ee_shape=values.get("ee_shape"),
            nominal_action=values.get("nominal_action"),
            safe_action=values.get("safe_action"),
            filter_status=values.get("filter_status") or FilterStatus(),
            obstacles=tuple(values.get("obstacles") or ()),
            tracked_objects=tuple(values.get("tracked_objects") or ()),
            target_estimate=values.get("target_estimate"),
            attention=values.get("attention"),
            object_poses=values.get("object_poses"),
            robot_body=values.get("robot_body"),
        )

    def values(self, root_context) -> dict:
        """quantity -> raw port value (for feeding a system's input ports)."""
        return {
            quantity: system.GetOutputPort(output).Eval(system.GetMyContextFromRoot(root_context))
            for quantity, (system, output) in self._ports.items()
        }
