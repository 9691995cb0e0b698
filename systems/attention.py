"""KNOWS attention blocks: one head's attention grid from the policy's chunks, and the target
estimator that turns grids and tracked ellipsoids into the attended target."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from knows_drake.attention.target import (
    TargetEstimate,
    TargetEstimatorConfig,
    TargetEstimatorState,
    step,
)
from knows_drake.policies.interface import ActionChunk
from knows_drake.systems.vla_policy import PolicyStep
from knows_drake.values import AGENTVIEW, CONTROL_PERIOD, FrozenMapping


@dataclass(frozen=True, eq=False)
class AttentionFrame:
    """The grid of the chunk inferred at this tick; None between inferences."""

    grid: np.ndarray | None


class AttentionExtractor(LeafSystem):
    """policy_step -> attention: `read_grid(chunk)` for each freshly inferred chunk.

    `read_grid` recomputes one head's action-query x vision-key attention from the chunk's
    hooked layer inputs (knows_drake.attention.extraction); the policy's fused forward pass is
    not touched. Direct feedthrough; Drake's output cache makes it once per tick.
    """

    def __init__(self, read_grid: Callable[[ActionChunk], np.ndarray]):
        super().__init__()
        self._read_grid = read_grid
        self._policy_step = self.DeclareAbstractInputPort(
            "policy_step", AbstractValue.Make(PolicyStep(None, 0))
        )
        self.DeclareAbstractOutputPort(
            "attention",
            lambda: AbstractValue.Make(AttentionFrame(None)),
            self._CalcAttention,
            prerequisites_of_calc={self._policy_step.ticket()},
        )

    def _CalcAttention(self, context, output):
        chunk = self._policy_step.Eval(context).chunk
        output.set_value(AttentionFrame(None if chunk is None else self._read_grid(chunk)))


@dataclass(frozen=True)
class _EstimatorState:
    time: float  # the tick whose frame `window` already holds (NaN: none yet)
    window: TargetEstimatorState
    estimate: TargetEstimate


_NO_ESTIMATE = TargetEstimate(target=None, reason="no attention frame yet", obstacles=())


class TargetEstimator(LeafSystem):
    """Attention grids + tracked ellipsoids -> the attended target (or none).

    Input ports: attention (AttentionFrame), tracked_objects (the EllipsoidTracker's tracks),
    cameras (mapping camera name -> CameraInfo; the grid's camera is used).
    Output ports: target_estimate (knows_drake.attention.target.TargetEstimate), target_labels
    (the target's label in a tuple, () while abstaining: for TrackedObstacles' excluded_labels).

    The window advances at each fresh grid, in an unrestricted update at the 20 Hz ticks; the
    outputs are direct feedthrough and idempotent, as knows_drake.systems describes.
    """

    def __init__(
        self,
        config: TargetEstimatorConfig | None = None,
        *,
        camera: str = AGENTVIEW,
        period: float = CONTROL_PERIOD,
    ):
        super().__init__()
        self._config = config or TargetEstimatorConfig()
        self._camera = camera
        self._attention = self.DeclareAbstractInputPort(
            "attention", AbstractValue.Make(AttentionFrame(None))
        )
        self._tracks = self.DeclareAbstractInputPort("tracked_objects", AbstractValue.Make(()))
        self._cameras = self.DeclareAbstractInputPort(
            "cameras", AbstractValue.Make(FrozenMapping({}))
        )
        self._state = self.DeclareAbstractState(
            AbstractValue.Make(_EstimatorState(float("nan"), TargetEstimatorState(), _NO_ESTIMATE))
        )
        prerequisites = {self.all_input_ports_ticket(), self.all_state_ticket()}
        self.DeclareAbstractOutputPort(
            "target_estimate",
            lambda: AbstractValue.Make(_NO_ESTIMATE),
            lambda context, output: output.set_value(self._now(context).estimate),
            prerequisites_of_calc=prerequisites,
        )
        self.DeclareAbstractOutputPort(
            "target_labels",
            lambda: AbstractValue.Make(()),
            self._CalcTargetLabels,
            prerequisites_of_calc=prerequisites,
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._Update)

    @property
    def config(self) -> TargetEstimatorConfig:
        return self._config

    def _now(self, context) -> _EstimatorState:
        state = context.get_abstract_state(int(self._state)).get_value()
        grid = self._attention.Eval(context).grid
        if grid is None or state.time == context.get_time():
            return state
        cameras = self._cameras.Eval(context)
        if self._camera not in cameras:
            raise ValueError(f"TargetEstimator: no camera {self._camera!r} among {sorted(cameras)}")
        objects = {
            track.label: track.ellipsoid
            for track in self._tracks.Eval(context)
            if track.ellipsoid is not None
        }
        window, estimate = step(self._config, state.window, grid, objects, cameras[self._camera])
        return _EstimatorState(context.get_time(), window, estimate)

    def _CalcTargetLabels(self, context, output):
        target = self._now(context).estimate.target
        output.set_value(() if target is None else (target,))

    def _Update(self, context, state):
        state.get_mutable_abstract_state(int(self._state)).set_value(self._now(context))
