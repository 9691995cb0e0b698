"""The robot-body model: its ellipsoids enclose LIBERO's Panda collision geometry, and its
one-step motion prediction matches what LIBERO's OSC does."""

import mujoco
import numpy as np
import pytest

from knows_drake.sim.panda import PANDA_GRIPPER_PARTS
from knows_drake.sim.robot_body import (
    ARM_LINK_BODIES,
    ARM_LINK_MARGIN,
    FINGER_JOINTS,
    FINGER_STEP_TRAVEL,
    GRIPPER_PART_BODIES,
    HAND_HALVES,
    PANDA_HOME_Q,
    SINGULAR_LINK_MARGIN,
    SINGULAR_VALUE_FLOOR,
    RobotBodyModel,
    calibrate_gripper_parts,
    gripper_parts,
    half_space_points,
    panda_model,
    part_geometry_points,
    rotation_vector,
)

OPENINGS = (0.0, 0.02, 0.04)  # each finger's joint position: closed, half, full (its range)


@pytest.fixture(scope="module")
def body(spatial_scene):
    return RobotBodyModel(spatial_scene.model)


def _posed(scene, q_arm, q_gripper):
    """A private MjData of the scene's model at the given joint positions, forwarded."""
    data = mujoco.MjData(scene.model)
    data.qpos[:] = scene.data.qpos
    data.qpos[:7] = q_arm
    for name, q in zip(FINGER_JOINTS.values(), q_gripper, strict=True):
        data.qpos[scene.model.joint(name).qposadr[0]] = q
    mujoco.mj_kinematics(scene.model, data)
    return data


def _arm_configurations(scene):
    rng = np.random.default_rng(0)
    q0 = scene.arm_joint_positions()
    return [q0, *(q0 + rng.uniform(-0.4, 0.4, 7) for _ in range(3))]


def test_calibration_constants_match_the_scene(spatial_scene):
    calibrated = calibrate_gripper_parts(spatial_scene.model, spatial_scene.data)
    for name, shape in PANDA_GRIPPER_PARTS.items():
        np.testing.assert_allclose(shape.semi_axes, calibrated[name].semi_axes, atol=1e-3)
        np.testing.assert_allclose(shape.p_FC, calibrated[name].p_FC, atol=1e-3)


def test_gripper_parts_enclose_the_gripper_at_every_opening(spatial_scene):
    model, site = spatial_scene.model, spatial_scene.model.site("gripper0_grip_site").id
    for q_arm in _arm_configurations(spatial_scene):
        for opening in OPENINGS:
            q_gripper = (opening, -opening)
            data = _posed(spatial_scene, q_arm, q_gripper)
            parts = gripper_parts(
                data.site_xpos[site], data.site_xmat[site].reshape(3, 3), q_gripper
            )
            R_WE = data.site_xmat[site].reshape(3, 3)
            p_WE = data.site_xpos[site]
            for part in parts:
                points = part_geometry_points(model, data, GRIPPER_PART_BODIES[part.name])
                assert len(points) >= 8
                if part.name in HAND_HALVES:  # each half: the hand's hull cut at E's y-z plane
                    points_E = (points - p_WE) @ R_WE
                    points = p_WE + half_space_points(points_E, HAND_HALVES[part.name]) @ R_WE.T
                assert part.ellipsoid.contains(points).all(), (part.name, opening)
            # A finger's ellipsoid also holds the finger one step's travel further either way.
            for part in parts[2:]:
                shape = PANDA_GRIPPER_PARTS[part.name]
                points = part_geometry_points(model, data, GRIPPER_PART_BODIES[part.name])
                step_W = FINGER_STEP_TRAVEL * (R_WE @ np.array(shape.axis_F))
                for sign in (-1.0, 1.0):
                    assert part.ellipsoid.contains(points + sign * step_W).all(), part.name


def test_fingers_slide_with_the_measured_opening():
    p_WE, R_WE = np.zeros(3), np.eye(3)
    closed = {p.name: p for p in gripper_parts(p_WE, R_WE, (0.0, 0.0))}
    opened = {p.name: p for p in gripper_parts(p_WE, R_WE, (0.04, -0.04))}
    shift = {n: opened[n].ellipsoid.center - closed[n].ellipsoid.center for n in closed}
    np.testing.assert_allclose(shift["hand1"], 0.0)
    np.testing.assert_allclose(shift["hand2"], 0.0)
    np.testing.assert_allclose(shift["finger1"], [-0.04, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(shift["finger2"], [0.04, 0.0, 0.0], atol=1e-6)
    # Near the fingertips (grip site level) the closed gripper is a few centimetres wide.
    half_width = max(closed[n].ellipsoid.support([1.0, 0, 0]) for n in ("finger1", "finger2"))
    assert half_width < 0.05


def test_links_enclose_their_collision_geometry(spatial_scene, body):
    for q_arm in _arm_configurations(spatial_scene):
        data = _posed(spatial_scene, q_arm, (0.02, -0.02))
        parts = {p.name: p for p in body.parts(q_arm, (0.02, -0.02))}
        for name, bodies in ARM_LINK_BODIES.items():
            points = part_geometry_points(spatial_scene.model, data, bodies)
            assert parts[name].ellipsoid.contains(points).all(), name
        np.testing.assert_allclose(
            parts["hand1"].ellipsoid.center,
            gripper_parts(
                data.site_xpos[spatial_scene.model.site("gripper0_grip_site").id],
                data.site_xmat[spatial_scene.model.site("gripper0_grip_site").id].reshape(3, 3),
                (0.02, -0.02),
            )[0].ellipsoid.center,
            atol=1e-9,
        )


def test_body_model_matches_the_scene_end_effector(spatial_scene, body):
    body.parts(spatial_scene.arm_joint_positions(), spatial_scene.gripper_qpos())
    p_WE, R_WE = body.end_effector_pose()
    X_WE = spatial_scene.X_WE()
    np.testing.assert_allclose(p_WE, X_WE.translation, atol=1e-9)
    np.testing.assert_allclose(R_WE, X_WE.rotation, atol=1e-9)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_joints_raise(body, bad):
    q_arm = np.zeros(7)
    q_arm[3] = bad
    with pytest.raises(ValueError, match="finite"):
        body.parts(q_arm, (0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        body.parts(np.zeros(7), (bad, 0.0))
    with pytest.raises(ValueError, match="finite"):
        gripper_parts(np.zeros(3), np.eye(3), (0.0, bad))


def test_links_grow_their_margin_near_a_singularity():
    body = RobotBodyModel(panda_model())
    # The elbow nearly straight and joints 5 and 7 nearly aligned: E's Jacobian is singular.
    singular_q = np.array([0.0, 0.177, 0.0, -0.467, 0.0, 0.001, 0.992])
    sizes = {}
    for label, q in (("regular", np.array(PANDA_HOME_Q)), ("singular", singular_q)):
        parts = {part.name: part for part in body.parts(q, np.zeros(2))}
        sizes[label] = body.end_effector_min_singular_value(), parts
    (regular_value, regular), (singular_value, singular) = sizes["regular"], sizes["singular"]
    assert regular_value > SINGULAR_VALUE_FLOOR > singular_value
    for name, shape in body.link_shapes.items():
        np.testing.assert_allclose(
            regular[name].ellipsoid.semi_axes, np.array(shape.semi_axes) + ARM_LINK_MARGIN
        )
        np.testing.assert_allclose(
            singular[name].ellipsoid.semi_axes, np.array(shape.semi_axes) + SINGULAR_LINK_MARGIN
        )
    # The gripper's parts are rigid in E: no prediction, no margin to grow.
    np.testing.assert_allclose(
        singular["hand1"].ellipsoid.semi_axes, PANDA_GRIPPER_PARTS["hand1"].semi_axes
    )


def test_link_motion_prediction_against_the_osc(spatial_scene, body):
    """Each link's one-step motion, predicted from the end-effector motion the OSC achieved,
    is within the links' margin at p95 and twice it at worst (benchmarks/arm_prediction.py
    measures the distribution over whole episodes)."""
    scene = spatial_scene
    rng = np.random.default_rng(1)
    errors = {name: [] for name in ARM_LINK_BODIES}
    q_gripper = scene.gripper_qpos()
    parts = body.parts(scene.arm_joint_positions(), q_gripper)
    action = np.zeros(7)
    for _ in range(40):
        # A smooth random command, as policies give (OSC saturation included).
        action[:6] = np.clip(0.7 * action[:6] + rng.normal(0.0, 0.4, 6), -1.0, 1.0)
        X_WE = scene.X_WE()
        scene.step(action)
        X_next = scene.X_WE()
        achieved = np.concatenate(
            [
                X_next.translation - X_WE.translation,
                rotation_vector(X_next.rotation @ X_WE.rotation.T),
            ]
        )
        after = body.parts(scene.arm_joint_positions(), q_gripper)
        for part, moved in zip(parts, after, strict=True):
            if part.name not in errors:
                continue
            actual = np.concatenate(
                [
                    moved.ellipsoid.center - part.ellipsoid.center,
                    rotation_vector(moved.ellipsoid.rotation @ part.ellipsoid.rotation.T),
                ]
            )
            error = actual - part.J_PE @ achieved
            reach = part.ellipsoid.semi_axes.max()
            errors[part.name].append(np.linalg.norm(error[:3]) + reach * np.linalg.norm(error[3:]))
        parts = after
    for name, values in errors.items():
        assert np.percentile(values, 95) <= ARM_LINK_MARGIN, name
        assert np.max(values) <= 2 * ARM_LINK_MARGIN, name


def test_robot_body_source_outputs_the_parts_and_stops_on_bad_joints():
    from pydrake.math import RigidTransform, RotationMatrix

    from knows_drake.sim.robot_body import PANDA_HOME_Q, panda_model
    from knows_drake.systems.robot_body import RobotBodySource

    source = RobotBodySource("arm", model=panda_model())
    context = source.CreateDefaultContext()
    body = source.body_model
    body.parts(PANDA_HOME_Q, (0.02, -0.02))
    p_WE, R_WE = body.end_effector_pose()
    source.GetInputPort("X_WE").FixValue(context, RigidTransform(RotationMatrix(R_WE), p_WE))
    source.GetInputPort("gripper").FixValue(context, [0.02, -0.02])
    source.GetInputPort("q_arm").FixValue(context, list(PANDA_HOME_Q))
    value = source.GetOutputPort("robot_body").Eval(context)
    assert [p.name for p in value.parts] == [
        "hand1", "hand2", "finger1", "finger2", "link3", "link4", "link5", "link6",
    ]  # fmt: skip
    assert value.invalid_reason == ""
    assert value.parts[0].rigid and not value.parts[-1].rigid
    source.GetInputPort("q_arm").FixValue(context, [0.0, np.nan, 0, 0, 0, 0, 0])
    value = source.GetOutputPort("robot_body").Eval(context)
    assert value.parts == () and "finite" in value.invalid_reason
    gripper = RobotBodySource("gripper")
    context = gripper.CreateDefaultContext()
    gripper.GetInputPort("X_WE").FixValue(context, RigidTransform(RotationMatrix(R_WE), p_WE))
    gripper.GetInputPort("gripper").FixValue(context, [0.02, -0.02])
    parts = gripper.GetOutputPort("robot_body").Eval(context).parts
    np.testing.assert_allclose(
        [p.ellipsoid.center for p in parts], [p.ellipsoid.center for p in value_parts(body)]
    )


def value_parts(body):
    from knows_drake.sim.robot_body import PANDA_HOME_Q

    return body.parts(PANDA_HOME_Q, (0.02, -0.02), arm=False)


def test_non_finite_joints_stop_the_filter(body):
    """RobotBodySource -> CbfQpFilter: a NaN joint position gives the emergency stop."""
    from pydrake.math import RigidTransform, RotationMatrix

    from knows_drake.cbf import CbfQpConfig, Obstacle
    from knows_drake.geometry import Ellipsoid
    from knows_drake.sim.robot_body import PANDA_HOME_Q, panda_model
    from knows_drake.systems.cbf_qp_filter import CbfQpFilter
    from knows_drake.systems.robot_body import RobotBodySource

    source = RobotBodySource("arm", model=panda_model())
    cbf_filter = CbfQpFilter(CbfQpConfig(robot_body="arm"))
    source_context, filter_context = (
        source.CreateDefaultContext(),
        cbf_filter.CreateDefaultContext(),
    )
    model = source.body_model
    model.parts(PANDA_HOME_Q, (0.02, -0.02))
    p_WE, R_WE = model.end_effector_pose()
    X_WE = RigidTransform(RotationMatrix(R_WE), p_WE)
    source.GetInputPort("X_WE").FixValue(source_context, X_WE)
    source.GetInputPort("gripper").FixValue(source_context, [0.02, -0.02])
    obstacle = Obstacle("o", Ellipsoid.sphere(p_WE + [0.0, 0.0, -0.2], 0.03))
    cbf_filter.GetInputPort("X_WE").FixValue(filter_context, X_WE)
    cbf_filter.GetInputPort("obstacles").FixValue(filter_context, (obstacle,))
    cbf_filter.GetInputPort("nominal_action").FixValue(filter_context, [0, 0, -0.5, 0, 0, 0, 1])
    for q_arm, stops in ((list(PANDA_HOME_Q), False), ([np.nan, *PANDA_HOME_Q[1:]], True)):
        source.GetInputPort("q_arm").FixValue(source_context, q_arm)
        value = source.GetOutputPort("robot_body").Eval(source_context)
        cbf_filter.GetInputPort("robot_body").FixValue(filter_context, value)
        status = cbf_filter.GetOutputPort("status").Eval(filter_context)
        assert status.emergency_stop == stops, status.reason
        if stops:
            assert "finite" in status.reason
            action = cbf_filter.GetOutputPort("safe_action").Eval(filter_context)
            np.testing.assert_array_equal(action, [0, 0, 0, 0, 0, 0, 1])
        else:
            assert status.part_names[-1] == "link6"


def test_diagrams_wire_the_robot_body(spatial_scene):
    from knows_drake.benchmark.ground_truth import libero_filter_config
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.systems.idle_policy import IdlePolicy

    for robot_body in ("gripper", "arm"):
        diagram = MakeSafeLiberoDiagram(
            "naive", spatial_scene, IdlePolicy(),
            filter_config=libero_filter_config(robot_body=robot_body),
        )  # fmt: skip
        source = diagram.GetSubsystemByName("robot_body")
        assert not source.carrying
        assert source.HasInputPort("q_arm") == (robot_body == "arm")
    diagram = MakeSafeLiberoDiagram("naive", spatial_scene, IdlePolicy())
    assert not diagram.HasSubsystemNamed("robot_body")
