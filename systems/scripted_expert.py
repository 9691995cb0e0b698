"""ScriptedExpertPolicy: the privileged scripted expert as a 20 Hz Drake block."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from knows_drake.cbf.actions import ACTION_SIZE
from knows_drake.policies.scripted_expert import ScriptedExpert
from knows_drake.values import CONTROL_PERIOD, FrozenMapping


class ScriptedExpertPolicy(LeafSystem):
    """Wraps a `ScriptedExpert`; its phase machine state lives in the Context.

    Input ports: X_WE (RigidTransform), gripper (2 finger joint positions, m), object_poses
    (mapping BDDL name -> RigidTransform X_WO), as LiberoSceneSystem outputs them.
    Output port: action (7-D normalised LIBERO delta action).

    Timing as in knows_drake.systems: the action is direct feedthrough from the inputs and the
    phase state, which a periodic discrete update advances at the same 20 Hz ticks.
    """

    def __init__(
        self, expert: ScriptedExpert, *, period: float = CONTROL_PERIOD, offset: float = 0.0
    ):
        super().__init__()
        self._expert = expert
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._gripper = self.DeclareVectorInputPort("gripper", 2)
        self._object_poses = self.DeclareAbstractInputPort(
            "object_poses", AbstractValue.Make(FrozenMapping({}))
        )
        self._phase_state = self.DeclareDiscreteState(expert.initial_state())
        prerequisites = {
            self._X_WE.ticket(),
            self._gripper.ticket(),
            self._object_poses.ticket(),
            self.discrete_state_ticket(self._phase_state),
        }
        self.DeclareVectorOutputPort(
            "action", ACTION_SIZE, self._CalcAction, prerequisites_of_calc=prerequisites
        )
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._Update)

    @property
    def expert(self) -> ScriptedExpert:
        return self._expert

    def ResetEpisode(self, root_context) -> None:
        """Puts the phase machine back to the start of the plan (call with the scene's reset)."""
        context = self.GetMyMutableContextFromRoot(root_context)
        context.SetDiscreteState(self._phase_state, self._expert.initial_state())

    def phase_state(self, root_context):
        """The expert's state vector in `root_context` (see ScriptedExpert.phase/step_index)."""
        context = self.GetMyContextFromRoot(root_context)
        return context.get_discrete_state(self._phase_state).value().copy()

    def _expert_step(self, context):
        # RigidTransforms -> 4x4 matrices: the expert is framework-free.
        X_WE = self._X_WE.Eval(context).GetAsMatrix4()
        object_poses = {
            name: X_WO.GetAsMatrix4() for name, X_WO in self._object_poses.Eval(context).items()
        }
        state = context.get_discrete_state(self._phase_state).value()
        return self._expert.step(state, X_WE, self._gripper.Eval(context), object_poses)

    def _CalcAction(self, context, output):
        action, _ = self._expert_step(context)
        output.SetFromVector(action)

    def _Update(self, context, discrete_state):
        _, next_state = self._expert_step(context)
        discrete_state.set_value(self._phase_state, next_state)
