"""Kinematic stand-ins for the robot and the policy, for filter demos and tests."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from knows_drake.cbf import ACTION_SIZE, OscActionScaling
from knows_drake.kinematic import apply_delta_action, goal_reaching_action


class KinematicEndEffector(LeafSystem):
    """An end effector that moves exactly by each commanded delta action, once per period.

    Input port: action (7-D normalised delta action). Output port: X_WE (RigidTransform), which
    depends on the state only, like a sampled robot state.
    """

    def __init__(
        self,
        X_WE0: RigidTransform,
        *,
        control_period: float = 0.05,
        scaling: OscActionScaling = OscActionScaling(),
    ):
        super().__init__()
        self._scaling = scaling
        self._action = self.DeclareVectorInputPort("action", ACTION_SIZE)
        initial = np.concatenate([X_WE0.translation(), X_WE0.rotation().matrix().reshape(-1)])
        self._state = self.DeclareDiscreteState(initial)
        self.DeclareStateOutputPort("state", self._state)  # p_WE then R_WE row-major
        self.DeclareAbstractOutputPort(
            "X_WE",
            lambda: AbstractValue.Make(RigidTransform()),
            self._CalcPose,
            prerequisites_of_calc={self.discrete_state_ticket(self._state)},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(control_period, 0.0, self._Step)

    def _pose(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = context.get_discrete_state(self._state).value()
        return x[:3], x[3:].reshape(3, 3)

    def _CalcPose(self, context, output):
        p_WE, R_WE = self._pose(context)
        output.set_value(RigidTransform(RotationMatrix(R_WE), p_WE))

    def _Step(self, context, discrete_state):
        p_WE, R_WE = self._pose(context)
        p_next, R_next = apply_delta_action(p_WE, R_WE, self._action.Eval(context), self._scaling)
        discrete_state.set_value(self._state, np.concatenate([p_next, R_next.reshape(-1)]))


class GoalReachingPolicy(LeafSystem):
    """Nominal policy: proportional translation towards a fixed goal, gripper open.

    Input port: X_WE. Output port: nominal_action.
    """

    def __init__(self, p_WG, *, gain: float = 1.0):
        super().__init__()
        self._p_WG = np.asarray(p_WG, dtype=float)
        self._gain = gain
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self.DeclareVectorOutputPort(
            "nominal_action",
            ACTION_SIZE,
            self._CalcAction,
            prerequisites_of_calc={self._X_WE.ticket()},
        )

    def _CalcAction(self, context, output):
        p_WE = self._X_WE.Eval(context).translation()
        output.SetFromVector(goal_reaching_action(p_WE, self._p_WG, gain=self._gain))
