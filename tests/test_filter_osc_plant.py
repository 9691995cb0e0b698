"""The OSC plant model: the certificate predicts the motion LIBERO's controller will make.

The closed loop here drives the end effector as robosuite's OSC does, not by the commanded
delta: each control step sets the goal to the pose plus the delta and integrates the critically
damped second-order response (kp = 150 1/s^2) over 25 substeps of 2 ms, so E keeps the velocity
it has. Intersections are judged by the independent oracle (tests/ellipsoid_oracle.py).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.cbf.osc_response import OscResponse
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import goal_reaching_action

from .ellipsoid_oracle import intersects

KP, SUBSTEPS, DT = 150.0, 25, 0.002


def rotation_matrix(phi):
    angle = np.linalg.norm(phi)
    if angle < 1e-12:
        return np.eye(3)
    k = phi / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class OscPlant:
    """E under an OSC: per axis x'' = kp (goal - x) - 2 sqrt(kp) x', semi-implicit Euler."""

    def __init__(self, p_WE, velocity=(0.0,) * 6):
        self.p, self.R = np.array(p_WE, dtype=float), np.eye(3)
        self.v, self.w = np.array(velocity[:3], dtype=float), np.array(velocity[3:], dtype=float)

    @property
    def velocity(self):
        return np.concatenate([self.v, self.w])

    def step(self, action, max_translation=0.05, max_rotation=0.5):
        goal = self.p + np.asarray(action[:3]) * max_translation
        rotation_goal, turned = np.asarray(action[3:6]) * max_rotation, np.zeros(3)
        kd = 2.0 * np.sqrt(KP)
        for _ in range(SUBSTEPS):
            self.v += DT * (KP * (goal - self.p) - kd * self.v)
            self.p += DT * self.v
            self.w += DT * (KP * (rotation_goal - turned) - kd * self.w)
            turned += DT * self.w
        self.R = rotation_matrix(turned) @ self.R


def run(config, plant, obstacle, goal, steps):
    """Steps towards `goal` through the filter; the steps after which E intersects."""
    qp, normals, hits, stops = CbfQp(config), {}, [], 0
    for step in range(steps):
        result = qp.filter(
            goal_reaching_action(plant.p, goal), plant.p, plant.R, [obstacle], normals,
            end_effector_velocity=plant.velocity,
        )  # fmt: skip
        normals = result.normals
        stops += result.status.emergency_stop
        plant.step(result.action)
        if intersects(qp.end_effector_ellipsoid(plant.p, plant.R), obstacle.ellipsoid):
            hits.append(step)
    return hits, stops


def sphere(radius=0.1):
    return Obstacle("o", Ellipsoid(np.zeros(3), np.eye(3), [radius] * 3))


def test_the_model_is_the_simulated_controllers_response():
    # What the OSC plant model claims, checked against the integration above.
    alpha, beta = OscResponse().gains()
    plant = OscPlant([0.0, 0.0, 0.0], velocity=[0.1, -0.05, 0.0, 0.0, 0.0, 0.0])
    plant.step([0.4, 0.2, -1.0, 0, 0, 0, 0])
    expected = alpha * np.array([0.02, 0.01, -0.05]) + beta * np.array([0.1, -0.05, 0.0])
    # Semi-implicit Euler at 2 ms, as MuJoCo integrates, is within 6 % of the exact response.
    np.testing.assert_allclose(plant.p, expected, atol=0.06 * np.abs(expected).max())


def arriving_at_the_margin():
    # E 0.5 mm outside the 5 mm margin of a 0.1 m sphere, coasting at it at 0.2 m/s (E's
    # ellipsoid reaches 0.05 m along x), its nominal aimed through the sphere.
    return OscPlant([0.1555, 0.0, 0.0], velocity=[-0.2, 0, 0, 0, 0, 0]), np.array([-0.3, 0, 0])


def test_the_kinematic_plant_model_lets_the_coasting_end_effector_in():
    # The commanded-delta model takes a zero command for standing still; the OSC coasts on.
    plant, goal = arriving_at_the_margin()
    hits, stops = run(CbfQpConfig(), plant, sphere(), goal, 40)
    assert hits and stops == 0


def test_the_osc_plant_model_keeps_it_out():
    plant, goal = arriving_at_the_margin()
    hits, stops = run(CbfQpConfig(plant="osc"), plant, sphere(), goal, 40)
    assert hits == [] and stops == 0
    # and sent head-on from afar at full speed
    hits, stops = run(CbfQpConfig(plant="osc"), OscPlant([0.45, 0, 0]), sphere(), goal, 80)
    assert hits == [] and stops == 0


@settings(max_examples=25, deadline=None)
@given(
    start=st.tuples(*[st.floats(-0.5, 0.5)] * 3).filter(lambda p: np.linalg.norm(p) > 0.3),
    speed=st.floats(0.0, 0.3),
    radius=st.floats(0.02, 0.15),
)
def test_approaches_with_any_carried_speed_never_intersect(start, speed, radius):
    # E starts moving towards the obstacle at up to 0.3 m/s, its nominal aimed through it.
    start = np.asarray(start)
    heading = -start / np.linalg.norm(start)
    plant = OscPlant(start, velocity=np.concatenate([speed * heading, np.zeros(3)]))
    hits, stops = run(CbfQpConfig(plant="osc"), plant, sphere(radius), -start, 60)
    assert hits == [] and stops == 0


@pytest.mark.parametrize(
    "velocity, reason",
    [
        (None, "needs the end effector's velocity"),
        ([np.nan, 0, 0, 0, 0, 0], "must be 6 finite numbers"),
        ([0.1, 0.2], "must be 6 finite numbers"),
        ([50.0, 0, 0, 0, 0, 0], "implausibly fast"),
    ],
)
def test_bad_velocity_input_stops_with_the_reason(velocity, reason):
    qp = CbfQp(CbfQpConfig(plant="osc"))
    result = qp.filter(
        [0.5, 0, 0, 0, 0, 0, -1], [0.3, 0, 0], np.eye(3), [sphere()],
        end_effector_velocity=velocity,
    )  # fmt: skip
    assert result.status.emergency_stop and reason in result.status.reason
    assert np.allclose(result.action[:6], 0.0)


def test_config_rejects_an_unknown_plant():
    with pytest.raises(ValueError, match="plant must be one of"):
        CbfQpConfig(plant="dynamic")
