"""The CBF-QP with a robot body of several parts: one part reproduces the single end-effector
ellipsoid, each (part, obstacle) pair is its own row, and unusable bodies stop the filter."""

import numpy as np
import pytest

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.cbf.qp import normal_key
from knows_drake.geometry import Ellipsoid
from knows_drake.values import RobotBody, RobotPart, rigid_part

from .ellipsoid_oracle import intersects

SEMI_AXES = np.array([0.03, 0.02, 0.05])
P_EC = np.array([0.0, 0.0, -0.04])


def _rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ee_part(p_WE, R_WE, name="end_effector"):
    return rigid_part(name, Ellipsoid(p_WE + R_WE @ P_EC, R_WE, SEMI_AXES), p_WE, R_WE)


def test_one_rigid_part_is_the_end_effector_ellipsoid():
    single = CbfQp(CbfQpConfig(ee_semi_axes=list(SEMI_AXES), p_EC=list(P_EC)))
    parts = CbfQp(CbfQpConfig(robot_body="gripper"))
    rng = np.random.default_rng(3)
    for _ in range(20):
        p_WE, R_WE = rng.uniform(-0.05, 0.05, 3), _rotation(rng.uniform(-1, 1))
        obstacle = Obstacle("o", Ellipsoid(rng.uniform(0.08, 0.14, 3), np.eye(3), [0.03] * 3))
        nominal = np.array([*rng.uniform(0.5, 1.0, 3), *rng.uniform(-0.2, 0.2, 3), 1.0])
        a = single.filter(nominal, p_WE, R_WE, [obstacle])
        b = parts.filter(nominal, p_WE, R_WE, [obstacle], robot_parts=[_ee_part(p_WE, R_WE)])
        np.testing.assert_allclose(a.action, b.action, atol=1e-6)
        assert a.status.certificate == b.status.certificate
        np.testing.assert_allclose(a.status.barrier_values, b.status.barrier_values, atol=1e-9)
        assert set(b.normals) == {normal_key("end_effector", "o")}


def test_every_part_gets_its_own_row_and_the_status_names_it():
    qp = CbfQp(CbfQpConfig(robot_body="arm"))
    p_WE, R_WE = np.zeros(3), np.eye(3)
    hand = _ee_part(p_WE, R_WE, "hand")
    # A "link" 20 cm behind E that moves twice as far as E per step (a lever arm).
    J = np.zeros((6, 6))
    J[:3, :3] = 2.0 * np.eye(3)
    link = RobotPart("link5", Ellipsoid([-0.2, 0.0, 0.0], np.eye(3), [0.04] * 3), J)
    # The link is 5 cm from its obstacle, the hand far from it; the nominal pushes -x.
    near_link = Obstacle("box", Ellipsoid([-0.29, 0.0, 0.0], np.eye(3), [0.04] * 3))
    far = Obstacle("far", Ellipsoid([0.5, 0.5, 0.5], np.eye(3), [0.04] * 3))
    nominal = np.array([-1.0, 0, 0, 0, 0, 0, 0])
    result = qp.filter(nominal, p_WE, R_WE, [near_link, far], robot_parts=[hand, link])
    status = result.status
    assert not status.emergency_stop
    assert status.part_names == ("hand", "link5")
    assert status.barrier_parts[0] == "link5"
    assert "link5" in status.active_parts
    assert status.active_obstacles[status.active_parts.index("link5")] == "box"
    # The link moves 2 dc: the step is cut so that it keeps clear of the box.
    moved = link.ellipsoid.translated(J[:3, :3] @ (result.action[:3] * 0.05))
    assert not intersects(moved, near_link.ellipsoid)
    assert set(result.normals) == {
        normal_key(part, obstacle) for part in ("hand", "link5") for obstacle in ("box", "far")
    }
    # The status carries each pair's hyperplane: the plane of the box's barrier is the link's,
    # halfway between the tangent planes h + margin apart (the spheres 9 cm apart: 1 cm gap).
    assert status.planes.normals.shape == (4, 3)
    n, point = status.plane("box")
    np.testing.assert_allclose(n, [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(point, [-0.245, 0, 0], atol=1e-6)
    assert status.plane_offset("box") == pytest.approx(-0.245, abs=1e-6)
    assert status.barrier_values[0] == pytest.approx(0.01 - qp.config.safety_margin, abs=1e-6)
    for part, ellipsoid in (("hand", hand.ellipsoid), ("link5", link.ellipsoid)):
        for obstacle in (near_link, far):
            n, point = status.plane(obstacle.name, part)
            gaps = [np.sqrt(n @ e.shape_matrix @ n) for e in (ellipsoid, obstacle.ellipsoid)]
            # From the plane to each tangent plane: the same distance, h(n) / 2 >= 0.
            to_part = n @ (ellipsoid.center - point) - gaps[0]
            to_obstacle = n @ (point - obstacle.ellipsoid.center) - gaps[1]
            assert to_part == pytest.approx(to_obstacle, abs=1e-12) and to_part > 0
    assert status.plane("box", "elbow") is None and status.plane("nothing") is None


@pytest.mark.parametrize(
    "parts, reason",
    [
        (RobotBody((), "robot body: the arm joint positions must be 7 finite numbers"), "finite"),
        ((), "no parts"),
        (None, "no parts given"),
    ],
)
def test_an_unusable_body_stops(parts, reason):
    qp = CbfQp(CbfQpConfig(robot_body="arm"))
    obstacle = Obstacle("o", Ellipsoid.sphere([0.3, 0, 0], 0.05))
    result = qp.filter([0.5, 0, 0, 0, 0, 0, 1.0], np.zeros(3), np.eye(3), [obstacle],
                       robot_parts=parts)  # fmt: skip
    assert result.status.emergency_stop
    assert reason in result.status.reason
    np.testing.assert_array_equal(result.action, [0, 0, 0, 0, 0, 0, 1.0])


def test_a_non_finite_motion_jacobian_stops():
    qp = CbfQp(CbfQpConfig(robot_body="arm"))
    J = np.eye(6)
    J[2, 4] = np.nan
    part = RobotPart("link5", Ellipsoid.sphere([0.0, 0.0, 0.3], 0.05), J)
    obstacle = Obstacle("o", Ellipsoid.sphere([0.3, 0, 0], 0.05))
    result = qp.filter([0.5, 0, 0, 0, 0, 0, 0], np.zeros(3), np.eye(3), [obstacle],
                       robot_parts=[part])  # fmt: skip
    assert result.status.emergency_stop and "Jacobian" in result.status.reason
