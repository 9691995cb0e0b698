"""IdlePolicy: holds still with the gripper open (for the idle false-positive measurement)."""

import numpy as np
from pydrake.systems.framework import LeafSystem

from knows_drake.cbf.actions import ACTION_SIZE

HOLD_STILL = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


class IdlePolicy(LeafSystem):
    """Output port: action, always zero motion with the gripper open. No inputs."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort(
            "action",
            ACTION_SIZE,
            lambda context, output: output.SetFromVector(HOLD_STILL),
            prerequisites_of_calc={self.nothing_ticket()},
        )
