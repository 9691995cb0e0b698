"""Obstacle sources for the CbfQpFilter's `obstacles` port."""

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import AbstractParameterIndex, LeafSystem


class ObstacleSnapshot(LeafSystem):
    """Outputs a fixed tuple of obstacles, set per episode (e.g. the Naive baseline's one
    ground-truth ellipsoid fitted at t = 0 and never updated).

    Output port: obstacles (tuple of knows_drake.cbf.Obstacle). The tuple is a parameter of the
    Context, so each episode (Context) carries its own snapshot.
    """

    def __init__(self, obstacles: tuple = ()):
        super().__init__()
        self._snapshot = self.DeclareAbstractParameter(AbstractValue.Make(tuple(obstacles)))
        self.DeclareAbstractOutputPort(
            "obstacles",
            lambda: AbstractValue.Make(()),
            self._CalcObstacles,
            prerequisites_of_calc={
                self.abstract_parameter_ticket(AbstractParameterIndex(self._snapshot))
            },
        )

    def SetObstacles(self, context, obstacles) -> None:
        """Replaces the snapshot in `context` (this system's own Context)."""
        context.get_mutable_abstract_parameter(self._snapshot).set_value(tuple(obstacles))

    def _CalcObstacles(self, context, output):
        output.set_value(context.get_abstract_parameter(self._snapshot).get_value())
