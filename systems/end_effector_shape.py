"""EndEffectorShape: the filter's end-effector ellipsoid from the robot state, per tick."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import AbstractParameterIndex, LeafSystem

from knows_drake.perception import carried_extent, end_effector_shape


class EndEffectorShape(LeafSystem):
    """The default gripper ellipsoid, or a taller one while the gripper holds one of the
    candidate objects (the task's target: privileged for tracked_oracle, estimated for KNOWS).

    Input ports: X_WE (RigidTransform), gripper (the two finger joint positions, m),
    tracked_objects (tuple of TrackedObject). Output port: ee_shape ([a_x, a_y, a_z, p_EC] in E,
    for CbfQpFilter's ee_shape port). The candidates are a parameter (`SetCandidates`).
    """

    def __init__(self, candidates: Sequence[str] = ()):
        super().__init__()
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._gripper = self.DeclareVectorInputPort("gripper", 2)
        self._tracks = self.DeclareAbstractInputPort("tracked_objects", AbstractValue.Make(()))
        self._candidates = self.DeclareAbstractParameter(AbstractValue.Make(tuple(candidates)))
        self.DeclareVectorOutputPort(
            "ee_shape",
            6,
            self._CalcShape,
            prerequisites_of_calc={
                self._X_WE.ticket(),
                self._gripper.ticket(),
                self._tracks.ticket(),
                self.abstract_parameter_ticket(AbstractParameterIndex(self._candidates)),
            },
        )

    def SetCandidates(self, context, labels: Sequence[str]) -> None:
        context.get_mutable_abstract_parameter(self._candidates).set_value(tuple(labels))

    def _CalcShape(self, context, output):
        X_WE = self._X_WE.Eval(context)
        R_WE, p_WE = X_WE.rotation().matrix(), X_WE.translation()
        fingers = self._gripper.Eval(context)
        candidates = set(context.get_abstract_parameter(self._candidates).get_value())
        carried = None
        for track in self._tracks.Eval(context):
            if track.label in candidates:
                carried = carried_extent(R_WE, p_WE, fingers, track.ellipsoid) or carried
        output.SetFromVector(np.asarray(end_effector_shape(carried)))
