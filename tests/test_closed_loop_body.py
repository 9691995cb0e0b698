"""Closed loop with the robot's body: the Panda (robosuite's model, MuJoCo's kinematics) sent at
goals past obstacles placed on the path of one of its parts, through the CBF-QP with the gripper
or arm body. The arm moves as the OSC's kinematic model says (dq = Jbar dx, integrated over the
step; with the arm body, the share of the step the OSC makes), and every part's true
ellipsoid at the resulting joint positions (forward kinematics, links without their prediction
margin) must stay clear of every obstacle."""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.sim.robot_body import (
    PANDA_HOME_Q,
    SINGULAR_VALUE_FLOOR,
    RobotBodyModel,
    panda_model,
)

from .ellipsoid_oracle import intersects

STEPS = 60
OSC_STEP_FRACTION = 150.0 / 24.5 * 0.05  # LIBERO's OSC: kp / kd * control period


@pytest.fixture(scope="module")
def bodies():
    model = panda_model()
    return RobotBodyModel(model), RobotBodyModel(model, link_margin=0.0)


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _scene(rng, parts, J_goal):
    """Obstacles on the path of a random part (its predicted motion towards the goal), and a
    few near the others, all clear of the body now."""
    obstacles = []
    for attempt in range(200):
        part = parts[rng.integers(len(parts))] if attempt % 2 == 0 or not obstacles else None
        if part is not None:
            path = J_goal[part.name]
            centre = part.ellipsoid.center + rng.uniform(0.4, 0.8) * path
        else:
            anchor = parts[rng.integers(len(parts))].ellipsoid.center
            centre = anchor + rng.uniform(-0.15, 0.15, 3)
        candidate = Ellipsoid(centre, _random_rotation(rng), rng.uniform(0.02, 0.06, 3))
        if any(intersects(p.ellipsoid.inflated(0.01), candidate) for p in parts):
            continue
        obstacles.append(Obstacle(f"o{len(obstacles)}", candidate))
        if len(obstacles) == 3:
            break
    return obstacles


@pytest.mark.slow
@pytest.mark.parametrize("robot_body", ["gripper", "arm"])
@settings(max_examples=24, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_no_part_ever_intersects(bodies, seed, robot_body):
    body, truth = bodies
    rng = np.random.default_rng(seed)
    arm = robot_body == "arm"
    qp = CbfQp(CbfQpConfig(robot_body=robot_body))
    q = np.array(PANDA_HOME_Q) + rng.uniform(-0.2, 0.2, 7)
    opening = rng.uniform(0.0, 0.04)
    fingers = np.array([opening, -opening])
    parts = body.parts(q, fingers, arm=arm)
    p_WE, R_WE = body.end_effector_pose()
    goal = p_WE + rng.uniform([-0.2, -0.2, -0.25], [0.2, 0.2, 0.05])
    J_goal = {p.name: p.J_PE[:3, :3] @ (goal - p_WE) for p in parts}
    obstacles = _scene(rng, parts, J_goal)
    assume(obstacles)
    normals, stops = {}, 0
    # The gripper's parts are rigid in E: the filter predicts them exactly, so the arm follows
    # the whole commanded step. The links are predicted to first order, which over a whole
    # 5 cm step errs by centimetres (the elbow's null-space drift); LIBERO's OSC moves about
    # kp / kd * dt = 0.31 of a held command per step, over which the measured error is 1.7 mm
    # at p99 (benchmarks/arm_prediction.py) and the links' margin holds.
    tracking = OSC_STEP_FRACTION if arm else 1.0
    limits = body.arm_joint_limits()
    for _ in range(STEPS):
        parts = body.parts(q, fingers, arm=arm)
        p_WE, R_WE = body.end_effector_pose()
        # Near the wrist singularity the links' motion is not predictable from E's (the joint
        # motion jumps): the arm body's promise is for configurations away from it.
        assume(not arm or body.end_effector_min_singular_value() >= SINGULAR_VALUE_FLOOR)
        nominal = np.zeros(7)
        nominal[:3] = np.clip((goal - p_WE) / 0.05, -1.0, 1.0)
        nominal[3:6] = rng.uniform(-0.1, 0.1, 3)  # a policy's small rotations
        result = qp.filter(nominal, p_WE, R_WE, obstacles, normals, robot_parts=parts)
        normals = result.normals
        stops += result.status.emergency_stop
        step = np.concatenate([result.action[:3] * 0.05, result.action[3:6] * 0.5])
        q = truth.tracked(q, fingers, tracking * step)  # the OSC's kinematic model
        # Where the arm cannot follow the step (a joint limit, near a singularity) no model of
        # the end effector's motion holds: such scenes are outside what the filter can promise.
        truth.parts(q, fingers, arm=False)
        p_next, R_next = truth.end_effector_pose()
        assume(np.linalg.norm(p_next - p_WE - tracking * step[:3]) < 2e-3)
        assume(np.all((q >= limits[:, 0]) & (q <= limits[:, 1])))
        assume(not arm or truth.end_effector_min_singular_value() >= SINGULAR_VALUE_FLOOR)
        for part in truth.parts(q, fingers, arm=arm):
            for obstacle in obstacles:
                assert not intersects(part.ellipsoid, obstacle.ellipsoid), (part.name, obstacle)
    assert stops < STEPS
