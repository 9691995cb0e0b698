"""VlaPolicy: a chunking VLA policy (the house VLA, pi0.5, a remote one) as a 20 Hz Drake block."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer

from knows_drake.cbf.actions import ACTION_SIZE
from knows_drake.policies.chunking import check_actions_per_chunk, proprio_state
from knows_drake.policies.interface import ActionChunk, Observation, Policy
from knows_drake.values import CONTROL_PERIOD


@dataclass(frozen=True)
class PolicyStep:
    """What the policy did at one tick: the chunk it inferred then (None between inferences)
    and the index of the executed action within the current chunk."""

    chunk: ActionChunk | None
    index_in_chunk: int


class VlaPolicy(LeafSystem):
    """Runs `policy` in receding horizon: the first `actions_per_chunk` actions of each chunk.

    Input ports: agentview_rgb, wrist_rgb ((H, W, 3) uint8, as LiberoSceneSystem outputs them),
    X_WE (RigidTransform), gripper (2 finger joint positions, m).
    Output ports: action (7-D normalised LIBERO delta action), policy_step (PolicyStep: the
    freshly inferred chunk with its hooked layer inputs, for the attention extractor).

    Timing as in knows_drake.systems: the output is direct feedthrough from the inputs and the
    discrete state (steps into the chunk, the chunk's actions), which a periodic discrete update
    advances. A new chunk is inferred in a cache entry, once per tick, when the current one is
    used up.
    """

    def __init__(
        self,
        policy: Policy,
        instruction: str,
        *,
        actions_per_chunk: int = 4,
        period: float = CONTROL_PERIOD,
    ):
        super().__init__()
        if not instruction.strip():
            raise ValueError("the instruction is empty")
        self._policy = policy
        self._instruction = instruction
        self._n = check_actions_per_chunk(actions_per_chunk, policy.chunk_length)
        image = np.zeros((1, 1, 3), np.uint8)
        self._agentview = self.DeclareAbstractInputPort("agentview_rgb", AbstractValue.Make(image))
        self._wrist = self.DeclareAbstractInputPort("wrist_rgb", AbstractValue.Make(image))
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._gripper = self.DeclareVectorInputPort("gripper", 2)
        # [steps taken from the stored chunk]; starts "used up" so the first tick infers.
        self._progress = self.DeclareDiscreteState(np.array([float(self._n)]))
        self._stored = self.DeclareDiscreteState(policy.chunk_length * ACTION_SIZE)
        prerequisites = {
            self.all_input_ports_ticket(),
            self.discrete_state_ticket(self._progress),
            self.discrete_state_ticket(self._stored),
        }
        self._fresh = self.DeclareCacheEntry(
            "fresh_chunk",
            ValueProducer(allocate=Value[object]().Clone, calc=self._CalcFreshChunk),
            prerequisites_of_calc=prerequisites,
        )
        self.DeclareVectorOutputPort(
            "action", ACTION_SIZE, self._CalcAction, prerequisites_of_calc=prerequisites
        )
        self.DeclareAbstractOutputPort(
            "policy_step",
            lambda: AbstractValue.Make(PolicyStep(None, 0)),
            self._CalcPolicyStep,
            prerequisites_of_calc=prerequisites,
        )
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._Update)

    @property
    def policy(self) -> Policy:
        return self._policy

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def actions_per_chunk(self) -> int:
        return self._n

    def ResetEpisode(self, root_context) -> None:
        """Forgets the current chunk (call with the scene's reset)."""
        self._policy.reset()
        context = self.GetMyMutableContextFromRoot(root_context)
        context.SetDiscreteState(self._progress, np.array([float(self._n)]))

    def observation(self, context) -> Observation:
        return Observation(
            agentview_rgb=self._agentview.Eval(context),
            wrist_rgb=self._wrist.Eval(context),
            state=proprio_state(
                self._X_WE.Eval(context).GetAsMatrix4(), self._gripper.Eval(context)
            ),
            instruction=self._instruction,
        )

    def _CalcFreshChunk(self, context, value):
        # (chunk,) or (None,): a cache entry cannot hold None itself.
        used = int(context.get_discrete_state(self._progress).value()[0])
        if used < self._n:
            value.set_value((None,))
            return
        chunk = self._policy.infer(self.observation(context))
        if chunk.actions.shape[0] != self._policy.chunk_length:
            raise ValueError(
                f"the policy returned {chunk.actions.shape[0]} actions; it declares "
                f"chunk_length {self._policy.chunk_length}"
            )
        value.set_value((chunk,))

    def _current(self, context) -> tuple[np.ndarray, int, ActionChunk | None]:
        """(the chunk's actions, the index executed now, the fresh chunk or None)."""
        (fresh,) = self._fresh.Eval(context)
        if fresh is not None:
            return fresh.actions, 0, fresh
        used = int(context.get_discrete_state(self._progress).value()[0])
        stored = context.get_discrete_state(self._stored).value()
        return stored.reshape(-1, ACTION_SIZE), used, None

    def _CalcAction(self, context, output):
        actions, index, _ = self._current(context)
        output.SetFromVector(actions[index])

    def _CalcPolicyStep(self, context, output):
        _, index, fresh = self._current(context)
        output.set_value(PolicyStep(fresh, index))

    def _Update(self, context, discrete_state):
        actions, index, _ = self._current(context)
        discrete_state.get_mutable_vector(self._progress).SetFromVector([index + 1.0])
        discrete_state.get_mutable_vector(self._stored).SetFromVector(actions.reshape(-1))
