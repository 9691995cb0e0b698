"""CbfQpFilter: the CBF-QP safety filter as a Drake LeafSystem."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.solvers import SolverInterface, SolverOptions
from pydrake.systems.framework import LeafSystem, ValueProducer

from knows_drake.cbf import ACTION_SIZE, CbfQp, CbfQpConfig, FilterResult, FilterStatus
from knows_drake.values import RobotBody

MAX_BODY_PARTS = 10  # normal slots per obstacle with a body of parts (the arm has 8, +1 held)


class CbfQpFilter(LeafSystem):
    """Filters a nominal end-effector delta action through the CBF-QP.

    Input ports:
        nominal_action: the policy's normalised 7-D action.
        X_WE: the end-effector pose (RigidTransform).
        obstacles: a tuple of knows_drake.cbf.Obstacle (frozen values).
        ee_shape (only with `ee_shape_input=True`; optional to connect): this step's
            end-effector ellipsoid [a_x, a_y, a_z, p_EC] in E (e.g. taller while carrying);
            unconnected, the configured one.
        robot_body (only where the config's robot_body is "gripper" or "arm"): the body's
            parts this step (knows_drake.values.RobotBody, e.g. from RobotBodySource); one
            without parts stops the filter with its reason.
        V_WE (only where the config's plant is "osc"): E's spatial velocity [v_WE; w_WE].
    Output ports:
        safe_action: the filtered 7-D action.
        status: a knows_drake.cbf.FilterStatus (h per obstacle, active rows, e-stop, reason,
            solve time).

    State: the virtual hyperplane normal of each obstacle (each (part, obstacle) pair with a
    body of parts), by name, updated once per control period, in a discrete state vector of
    `max_remembered_obstacles` slots [name id, n_x, n_y, n_z] (per part with a body of parts;
    normals beyond that start each step afresh, as `CbfQpConfig.initial_normal` says).

    Timing as in knows_drake.systems: safe_action adds no tick of lag, and the update at t_k
    stores the normals of that same solve (one cached solve serves both).
    """

    def __init__(
        self,
        config: CbfQpConfig | None = None,
        *,
        solver: str | SolverInterface | None = None,
        solver_options: Mapping[str, object] | SolverOptions | None = None,
        control_period: float = 0.05,
        max_remembered_obstacles: int = 32,
        ee_shape_input: bool = False,
    ):
        super().__init__()
        self._qp = CbfQp(config, solver=solver, solver_options=solver_options)
        body_parts = self._qp.config.robot_body != "end_effector"
        self._slots = max_remembered_obstacles * (MAX_BODY_PARTS if body_parts else 1)
        # Interning table name -> id for the state slots. It only grows and is a pure function of
        # the names seen, so it is shared by all Contexts without being state.
        self._name_ids: dict[str, int] = {}
        self._names_by_id: dict[int, str] = {}
        self._nominal_action = self.DeclareVectorInputPort("nominal_action", ACTION_SIZE)
        self._X_WE = self.DeclareAbstractInputPort("X_WE", AbstractValue.Make(RigidTransform()))
        self._obstacles = self.DeclareAbstractInputPort("obstacles", AbstractValue.Make(()))
        self._normals = self.DeclareDiscreteState(np.zeros(4 * self._slots))
        self._ee_shape = self.DeclareVectorInputPort("ee_shape", 6) if ee_shape_input else None
        self._robot_body = (
            self.DeclareAbstractInputPort("robot_body", AbstractValue.Make(RobotBody()))
            if body_parts
            else None
        )
        self._V_WE = (
            self.DeclareVectorInputPort("V_WE", 6) if self._qp.config.plant == "osc" else None
        )

        empty_result = FilterResult(np.zeros(ACTION_SIZE), {}, FilterStatus())
        self._result = self.DeclareCacheEntry(
            "filter_result",
            ValueProducer(allocate=AbstractValue.Make(empty_result).Clone, calc=self._CalcResult),
            prerequisites_of_calc={
                self.input_port_ticket(self._nominal_action.get_index()),
                self.input_port_ticket(self._X_WE.get_index()),
                self.input_port_ticket(self._obstacles.get_index()),
                self.discrete_state_ticket(self._normals),
                *([self._ee_shape.ticket()] if self._ee_shape is not None else []),
                *([self._robot_body.ticket()] if self._robot_body is not None else []),
                *([self._V_WE.ticket()] if self._V_WE is not None else []),
            },
        )
        self.DeclareVectorOutputPort(
            "safe_action",
            ACTION_SIZE,
            self._CalcSafeAction,
            prerequisites_of_calc={self._result.ticket()},
        )
        self.DeclareAbstractOutputPort(
            "status",
            lambda: AbstractValue.Make(FilterStatus()),
            self._CalcStatus,
            prerequisites_of_calc={self._result.ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(control_period, 0.0, self._UpdateNormals)

    @property
    def qp(self) -> CbfQp:
        return self._qp

    def carried_normals(self, root_context) -> dict[str, np.ndarray]:
        """The virtual normals this filter carries into the tick of `root_context` (the
        diagram's), from its discrete state: by obstacle name, or "part|obstacle" with a body
        of parts. The tick refines each at the current pose (FilterStatus.plane_normals)."""
        context = self.GetMyContextFromRoot(root_context)
        return self._decode(context.get_discrete_state(self._normals).value())

    def _CalcResult(self, context, value):
        X_WE = self._X_WE.Eval(context)
        obstacles = self._obstacles.Eval(context) if self._obstacles.HasValue(context) else ()
        result = self._qp.filter(
            self._nominal_action.Eval(context),
            X_WE.translation(),
            X_WE.rotation().matrix(),
            obstacles,
            self._decode(context.get_discrete_state(self._normals).value()),
            ee_shape=(
                self._ee_shape.Eval(context)
                if self._ee_shape is not None and self._ee_shape.HasValue(context)
                else None
            ),
            robot_parts=(
                self._robot_body.Eval(context)
                if self._robot_body is not None and self._robot_body.HasValue(context)
                else None
            ),
            end_effector_velocity=(
                self._V_WE.Eval(context)
                if self._V_WE is not None and self._V_WE.HasValue(context)
                else None
            ),
        )
        value.set_value(result)

    def _decode(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        rows = slots.reshape(self._slots, 4)
        return {self._names_by_id[int(row[0])]: row[1:].copy() for row in rows if row[0] > 0}

    def _encode(self, normals) -> np.ndarray:
        rows = np.zeros((self._slots, 4))
        for slot, (name, normal) in enumerate(list(normals.items())[: self._slots]):
            if name not in self._name_ids:
                self._name_ids[name] = len(self._name_ids) + 1  # 0 marks an empty slot
                self._names_by_id[self._name_ids[name]] = name
            rows[slot] = (self._name_ids[name], *normal)
        return rows.reshape(-1)

    def _CalcSafeAction(self, context, output):
        output.SetFromVector(self._result.Eval(context).action)

    def _CalcStatus(self, context, output):
        output.set_value(self._result.Eval(context).status)

    def _UpdateNormals(self, context, discrete_state):
        result = self._result.Eval(context)
        # Remember the obstacles of this step first, then older ones while slots remain (keys
        # are obstacle names, or "part|obstacle" with a body of parts).
        current = set(result.status.obstacle_names)
        ordered = {k: v for k, v in result.normals.items() if k.rpartition("|")[2] in current}
        ordered.update((k, v) for k, v in result.normals.items() if k not in ordered)
        discrete_state.set_value(self._normals, self._encode(ordered))
