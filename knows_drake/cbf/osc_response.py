"""What LIBERO's OSC makes of one commanded end-effector step: a model of its response.

robosuite's OSC_POSE sets its goal to the current pose plus the commanded delta d and then, for
one control step T, drives the end effector with the force kp (goal - x) - kd x_dot through the
operational-space inertia, which decouples the axes into critically damped second-order systems
(kp = 150 1/s^2, damping ratio 1). Over T the error e = x - goal evolves as
e(t) = Phi(t) e(0) with Phi = expm([[0, 1], [-kp, -2 zeta sqrt(kp)]] t), so the realised step is

    dx = alpha d + beta v0,    alpha = 1 - Phi_00(T),   beta = Phi_01(T),

with v0 the velocity the end effector carries into the step: at kp = 150 and T = 50 ms only
about 13 % of the commanded delta is realised within its own step, the rest (and the carried
motion) in the steps after. The same holds for the rotation with the angular velocity.
"""

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class OscResponse:
    """One control step of a critically damped (by default) OSC holding goal = x + d."""

    # The controller's stiffness kp [1/s^2] and damping ratio (robosuite's OSC_POSE defaults).
    stiffness: float = 150.0
    damping_ratio: float = 1.0
    # The control step T [s] (LIBERO: 20 Hz).
    time_step: float = 0.05

    def __post_init__(self):
        if not (self.stiffness > 0 and self.damping_ratio >= 0 and self.time_step > 0):
            raise ValueError(
                "OscResponse needs stiffness > 0, damping_ratio >= 0 and time_step > 0, got "
                f"{self.stiffness}, {self.damping_ratio}, {self.time_step}"
            )

    def transition(self) -> np.ndarray:
        """Phi(T), the 2x2 map of (error, velocity) over one step."""
        omega = np.sqrt(self.stiffness)
        A = np.array([[0.0, 1.0], [-self.stiffness, -2.0 * self.damping_ratio * omega]])
        return expm(A * self.time_step)

    def gains(self) -> tuple[float, float]:
        """(alpha, beta): realised step = alpha * commanded delta + beta * carried velocity."""
        phi = self.transition()
        return float(1.0 - phi[0, 0]), float(phi[0, 1])

    def step(self, commanded, velocity) -> np.ndarray:
        """The realised displacement over one step for a commanded delta and the velocity at
        its start (any shape, elementwise: each axis is its own decoupled system)."""
        alpha, beta = self.gains()
        return alpha * np.asarray(commanded, dtype=float) + beta * np.asarray(velocity, dtype=float)

    def velocity_after(self, commanded, velocity) -> np.ndarray:
        """The velocity at the step's end."""
        phi = self.transition()
        return -phi[1, 0] * np.asarray(commanded, dtype=float) + phi[1, 1] * np.asarray(
            velocity, dtype=float
        )
