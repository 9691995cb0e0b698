"""RobotBodySource: the robot body the safety filter protects, per tick, from the robot state."""

from __future__ import annotations

from collections.abc import Sequence

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import AbstractParameterIndex, LeafSystem

from knows_drake.perception import carried_extent
from knows_drake.sim.robot_body import RobotBodyModel, gripper_parts
from knows_drake.values import RobotBody, rigid_part


class RobotBodySource(LeafSystem):
    """The gripper's parts (hand, two fingers at the measured opening) and, for the arm body,
    the arm links with their one-step motion through the arm's kinematics
    (knows_drake.sim.robot_body).

    Input ports: X_WE (RigidTransform), gripper (2 finger joint positions, m), q_arm (the arm's
    7 joint positions, rad; arm body only), tracked_objects (with `carrying`: tuple of
    TrackedObject). Output port: robot_body (RobotBody; no parts and the reason when an input
    is not finite, which stops the filter).

    With `carrying`, a held candidate object (`SetCandidates`: the task's target) becomes one
    more part, its tracked ellipsoid rigidly attached to the end effector.
    """

    def __init__(self, robot_body: str, *, model=None, carrying: bool = False):
        super().__init__()
        if robot_body not in ("gripper", "arm"):
            raise ValueError(f"robot_body must be 'gripper' or 'arm', got {robot_body!r}")
        if robot_body == "arm" and model is None:
            raise ValueError("the arm body needs the robot's MjModel (e.g. scene.model)")
        self._model = RobotBodyModel(model) if robot_body == "arm" else None
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._gripper = self.DeclareVectorInputPort("gripper", 2)
        prerequisites = {self._X_WE.ticket(), self._gripper.ticket()}
        self._q_arm = None
        if self._model is not None:
            self._q_arm = self.DeclareVectorInputPort("q_arm", 7)
            prerequisites.add(self._q_arm.ticket())
        self._tracks = self._candidates = None
        if carrying:
            self._tracks = self.DeclareAbstractInputPort("tracked_objects", AbstractValue.Make(()))
            self._candidates = self.DeclareAbstractParameter(AbstractValue.Make(()))
            prerequisites |= {
                self._tracks.ticket(),
                self.abstract_parameter_ticket(AbstractParameterIndex(self._candidates)),
            }
        self.DeclareAbstractOutputPort(
            "robot_body",
            lambda: AbstractValue.Make(RobotBody()),
            self._CalcBody,
            prerequisites_of_calc=prerequisites,
        )

    @property
    def body_model(self) -> RobotBodyModel | None:
        return self._model

    @property
    def carrying(self) -> bool:
        """Whether a held candidate object becomes a part (`SetCandidates`)."""
        return self._candidates is not None

    def SetCandidates(self, context, labels: Sequence[str]) -> None:
        """The objects that count as held when the gripper closes on them (carrying only)."""
        if self._candidates is None:
            raise RuntimeError("RobotBodySource was built without carrying")
        context.get_mutable_abstract_parameter(self._candidates).set_value(tuple(labels))

    def _CalcBody(self, context, output):
        X_WE = self._X_WE.Eval(context)
        p_WE, R_WE = X_WE.translation(), X_WE.rotation().matrix()
        fingers = self._gripper.Eval(context)
        try:
            if self._model is None:
                parts = gripper_parts(p_WE, R_WE, fingers)
            else:
                parts = self._model.parts(self._q_arm.Eval(context), fingers)
        except ValueError as error:
            output.set_value(RobotBody((), f"robot body: {error}"))
            return
        if self._tracks is not None:
            candidates = set(context.get_abstract_parameter(self._candidates).get_value())
            for track in self._tracks.Eval(context):
                if track.label in candidates and carried_extent(
                    R_WE, p_WE, fingers, track.ellipsoid
                ):
                    parts = (*parts, rigid_part("held", track.ellipsoid, p_WE, R_WE))
                    break
        output.set_value(RobotBody(tuple(parts)))
