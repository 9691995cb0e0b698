"""The robot body the safety filter protects: ellipsoids of LIBERO's Panda gripper parts and arm
links, and their motion over one control step predicted through the arm's kinematics.

Frames: W world, E the end effector (the grip site LIBERO's OSC tracks), B a part's MuJoCo body,
C a part's ellipsoid (centre and principal axes).

- Gripper parts (hand1, hand2, finger1, finger2) are rigid in E except that each finger slides
  along its joint axis: their ellipsoids are stored in E for closed fingers (q = 0) and shifted
  by q along that axis (`gripper_parts`). The hand, a flat box 20 cm across the fingers, is two
  ellipsoids, its halves on either side of E's y-z plane (finger 1's side, then finger 2's): one
  ellipsoid of the whole hand reached 15 cm along x and down to the fingertips' height. Each
  finger's ellipsoid encloses the finger over one step's travel either way
  (FINGER_STEP_TRAVEL), so the fingers' own motion needs no term in the filter.
- Arm links: ellipsoids in their body frames (`RobotBodyModel`). Over one step the filter commands
  an end-effector motion V = [dc; dtheta] (world frame, at E). The OSC tracks it through the
  dynamically consistent pseudo-inverse of E's Jacobian J, dq = Jbar V with
  Jbar = M^-1 J^T (J M^-1 J^T)^-1, and a link's ellipsoid then moves by J_C dq, J_C the link's
  Jacobian at the ellipsoid's centre. The product J_PE = J_C Jbar (6 x 6) is the part's motion
  Jacobian (`RobotPart`).

Kinematics run on MuJoCo itself (mj_kinematics, mj_comPos, mj_makeM, mj_jacSite, mj_jac) on a
private MjData of a copy of the model: the Jacobians and the mass matrix (armature included) are
the ones LIBERO's OSC computes, which a Drake plant parsed from robosuite's MJCF would only
approximate. Every ellipsoid is the minimum-volume ellipsoid of its part's collision geometry
(fit_enclosing_ellipsoid), semi-axes rounded up by CALIBRATION_ROUND_UP.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from knows_drake.geometry import Ellipsoid, fit_enclosing_ellipsoid
from knows_drake.sim.libero_setup import ensure_libero_offline
from knows_drake.sim.object_geometry import collision_geoms, geom_world_points
from knows_drake.values import RobotPart, rigid_part

CALIBRATION_ROUND_UP = 0.003  # m added to every fitted semi-axis (then rounded up to the mm)
FINGER_STEP_TRAVEL = 0.006  # m: a finger moves at most 4.9 mm per control step (measured)
ARM_LINK_MARGIN = 0.003  # m added to each link's semi-axes: the one-step prediction's error
# against LIBERO's OSC, p99 over expert and noisy-expert episodes (benchmarks/arm_prediction.py)
SINGULAR_LINK_MARGIN = 0.005  # m, instead, below SINGULAR_VALUE_FLOOR: the error's largest there

# [m per rad] Below this smallest singular value of E's Jacobian (near a singular configuration:
# joints 5 and 7 aligned, or the elbow straight) the links' one-step prediction does not hold:
# the joint motion that tracks an end-effector step grows without bound and jumps. The arm
# body's guarantee is for configurations above it; benchmarks/arm_prediction.py measures how
# often episodes come below it and how large the prediction's error is there.
SINGULAR_VALUE_FLOOR = 0.03

ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = {"finger1": "gripper0_finger_joint1", "finger2": "gripper0_finger_joint2"}
EEF_SITE = "gripper0_grip_site"

HAND_BODIES = ("gripper0_right_gripper",)
GRIPPER_PART_BODIES = {
    "hand1": HAND_BODIES,  # x <= 0 in E, finger 1's side
    "hand2": HAND_BODIES,  # x >= 0 in E
    "finger1": ("gripper0_leftfinger", "gripper0_finger_joint1_tip"),
    "finger2": ("gripper0_rightfinger", "gripper0_finger_joint2_tip"),
}
HAND_HALVES = {"hand1": -1.0, "hand2": 1.0}  # the sign of E's x on each half
GRIPPER_PART_NAMES = tuple(GRIPPER_PART_BODIES)

# Links whose collision geometry meets objects in the benchmark: the forearm (link 5) and wrist
# (link 6) most, the elbow (link 4) sometimes; link 3 shares the elbow. Link 7 has no collision
# geometry in robosuite's Panda (its flange lies inside the hand's mesh).
ARM_LINK_BODIES = {f"link{i}": (f"robot0_link{i}",) for i in (3, 4, 5, 6)}
ARM_LINK_NAMES = tuple(ARM_LINK_BODIES)


@dataclass(frozen=True)
class PartShape:
    """A part's ellipsoid in a frame F it is rigid in: semi-axes, R_FC (as a rotation vector) and
    p_FC. For a finger F is E at closed fingers and `axis_F` the finger's sliding direction."""

    semi_axes: tuple[float, float, float]
    rotation_vector_FC: tuple[float, float, float]
    p_FC: tuple[float, float, float]
    axis_F: tuple[float, float, float] | None = None
    finger_index: int | None = None  # which of the two finger joint positions moves it

    @functools.cached_property
    def R_FC(self) -> np.ndarray:
        return rotation_matrix(self.rotation_vector_FC)


def rotation_matrix(rotation_vector) -> np.ndarray:
    """R = exp([w]x) (Rodrigues)."""
    w = np.asarray(rotation_vector, dtype=float)
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = skew(w / angle)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def rotation_vector(R) -> np.ndarray:
    """w with exp([w]x) = R, |w| <= pi."""
    R = np.asarray(R, dtype=float)
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos_angle)
    if angle < 1e-9:
        return np.zeros(3)
    if angle > math.pi - 1e-6:  # near a half turn: the axis from R + I
        B = (R + np.eye(3)) / 2.0
        axis = B[:, int(np.argmax(np.diag(B)))]
        return angle * axis / np.linalg.norm(axis)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return angle * axis / (2.0 * math.sin(angle))


def skew(v) -> np.ndarray:
    x, y, z = (float(c) for c in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ---------------------------------------------------------------------------- calibration


def _body_ids(model, names: Sequence[str]) -> list[int]:
    return [int(model.body(name).id) for name in names]


def part_geometry_points(model, data, bodies: Sequence[str]) -> np.ndarray:
    """World points (N, 3) on the collision geoms of the given bodies (hull = the geometry)."""
    ids = set(_body_ids(model, bodies))
    geoms = np.flatnonzero(np.isin(model.geom_bodyid, list(ids)))
    colliding = collision_geoms(model, geoms)
    colliding = colliding[(model.geom_contype[colliding] | model.geom_conaffinity[colliding]) != 0]
    return geom_world_points(model, data, colliding)


def _rounded_shape(fit: Ellipsoid, *, axis_F=None, finger_index=None) -> PartShape:
    semi_axes = np.ceil((fit.semi_axes + CALIBRATION_ROUND_UP) * 1000.0) / 1000.0
    return PartShape(
        semi_axes=tuple(float(a) for a in semi_axes),
        rotation_vector_FC=tuple(float(w) for w in np.round(rotation_vector(fit.rotation), 4)),
        p_FC=tuple(float(x) for x in np.round(fit.center, 4)),
        axis_F=None if axis_F is None else tuple(float(a) for a in np.round(axis_F, 6)),
        finger_index=finger_index,
    )


def _in_frame(points_W, p_WF, R_WF) -> np.ndarray:
    return (np.asarray(points_W) - p_WF) @ np.asarray(R_WF)


def half_space_points(points, sign: float, axis: int = 0) -> np.ndarray:
    """Points whose convex hull is hull(points) cut to sign * x_axis >= 0: the points on that
    side and where each segment between the two sides crosses the plane (a polytope's section
    is the hull of its edges' crossings, and every edge is such a segment)."""
    points = np.asarray(points, dtype=float)
    side = sign * points[:, axis]
    inner, outer = points[side >= 0.0], points[side < 0.0]
    a, b = inner[:, np.newaxis, :], outer[np.newaxis, :, :]
    t = a[..., axis] / (a[..., axis] - b[..., axis])  # where the segment a -> b meets x = 0
    crossings = (a + t[..., np.newaxis] * (b - a)).reshape(-1, 3)
    return np.vstack([inner, crossings])


def calibrate_gripper_parts(model, data) -> dict[str, PartShape]:
    """The gripper parts' ellipsoids in E at closed fingers, from the collision geometry in a
    forwarded MjData (any arm configuration and finger opening)."""
    site = int(model.site(EEF_SITE).id)
    p_WE = data.site_xpos[site].copy()
    R_WE = data.site_xmat[site].reshape(3, 3).copy()
    shapes = {}
    for name, bodies in GRIPPER_PART_BODIES.items():
        points_E = _in_frame(part_geometry_points(model, data, bodies), p_WE, R_WE)
        if name in HAND_HALVES:
            half = half_space_points(points_E, HAND_HALVES[name])
            shapes[name] = _rounded_shape(fit_enclosing_ellipsoid(half))
            continue
        joint = model.joint(FINGER_JOINTS[name])
        q = float(data.qpos[int(joint.qposadr[0])])
        R_WB = data.xmat[int(joint.bodyid[0])].reshape(3, 3)
        axis_E = R_WE.T @ R_WB @ model.jnt_axis[int(joint.id)]
        closed = points_E - q * axis_E  # the finger at q = 0
        swept = np.vstack([closed + s * FINGER_STEP_TRAVEL * axis_E for s in (-1.0, 0.0, 1.0)])
        shapes[name] = _rounded_shape(
            fit_enclosing_ellipsoid(swept),
            axis_F=axis_E,
            finger_index=list(FINGER_JOINTS).index(name),
        )
    return shapes


def calibrate_link_shapes(model, data, links: Mapping[str, Sequence[str]] = ARM_LINK_BODIES):
    """Each link's ellipsoid in its (first) body's frame B, from its collision geometry."""
    shapes = {}
    for name, bodies in links.items():
        body = _body_ids(model, bodies)[0]
        points_B = _in_frame(
            part_geometry_points(model, data, bodies),
            data.xpos[body],
            data.xmat[body].reshape(3, 3),
        )
        shapes[name] = _rounded_shape(fit_enclosing_ellipsoid(points_B))
    return shapes


# ---------------------------------------------------------------------------- the gripper


def _default_gripper_parts() -> Mapping[str, PartShape]:
    from knows_drake.sim import panda  # imports this module: read at call time

    return panda.PANDA_GRIPPER_PARTS


def _finite_vector(value, size: int, what: str) -> np.ndarray:
    vector = np.asarray(value, dtype=float).reshape(-1)
    if vector.shape != (size,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"{what} must be {size} finite numbers, got {value!r}")
    return vector


def gripper_parts(
    p_WE,
    R_WE,
    q_gripper,
    shapes: Mapping[str, PartShape] | None = None,
) -> tuple[RobotPart, ...]:
    """The gripper parts in W at the end-effector pose and finger joint positions `q_gripper`
    (2,), each rigid in E for one step. ValueError for non-finite input."""
    if shapes is None:
        shapes = _default_gripper_parts()
    p_WE = _finite_vector(p_WE, 3, "p_WE")
    R_WE = np.asarray(R_WE, dtype=float)
    if R_WE.shape != (3, 3) or not np.all(np.isfinite(R_WE)):
        raise ValueError("R_WE must be a finite 3x3 matrix")
    q = _finite_vector(q_gripper, 2, "the finger joint positions")
    parts = []
    for name, shape in shapes.items():
        p_EC = np.array(shape.p_FC)
        if shape.axis_F is not None:
            p_EC = p_EC + q[shape.finger_index] * np.array(shape.axis_F)
        ellipsoid = Ellipsoid(p_WE + R_WE @ p_EC, R_WE @ shape.R_FC, shape.semi_axes)
        parts.append(rigid_part(name, ellipsoid, p_WE, R_WE))
    return tuple(parts)


# ---------------------------------------------------------------------------- the arm


class RobotBodyModel:
    """The Panda's body parts with their one-step motion, on a private copy of a MuJoCo model
    that contains the robot (a LIBERO scene's, or the robot alone: `panda_model()`).

    `parts(q_arm, q_gripper)` -> the gripper parts and the arm links (RobotPart, in W), with
    each link's motion Jacobian J_PE at that configuration; each link's ellipsoid is grown by
    `link_margin` for the prediction's error (`singular_link_margin` where E's Jacobian is within
    SINGULAR_VALUE_FLOOR of singular). Not thread-safe (one MjData).
    """

    def __init__(
        self,
        model,
        *,
        links: Mapping[str, Sequence[str]] = ARM_LINK_BODIES,
        gripper: Mapping[str, PartShape] | None = None,
        link_shapes: Mapping[str, PartShape] | None = None,
        link_margin: float = ARM_LINK_MARGIN,
        singular_link_margin: float | None = None,
    ):
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        self._mujoco = mujoco
        self._model = copy.deepcopy(model)
        self._data = mujoco.MjData(self._model)
        m = self._model
        self._qpos_arm = np.array([int(m.joint(j).qposadr[0]) for j in ARM_JOINTS])
        self._dof_arm = np.array([int(m.joint(j).dofadr[0]) for j in ARM_JOINTS])
        self._qpos_fingers = np.array([int(m.joint(j).qposadr[0]) for j in FINGER_JOINTS.values()])
        self._site = int(m.site(EEF_SITE).id)
        self._link_bodies = {name: _body_ids(m, bodies)[0] for name, bodies in links.items()}
        self._gripper = dict(_default_gripper_parts() if gripper is None else gripper)
        if link_shapes is None:
            self._forward(self._model.qpos0[self._qpos_arm], np.zeros(2), inertia=False)
            link_shapes = calibrate_link_shapes(m, self._data, links)
        self._link_shapes = dict(link_shapes)
        self._link_margin = float(link_margin)
        # Scaled with the margin given (a margin of 0 for the true shapes stays 0).
        self._singular_link_margin = float(
            link_margin * SINGULAR_LINK_MARGIN / ARM_LINK_MARGIN
            if singular_link_margin is None
            else singular_link_margin
        )
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._M = np.zeros((m.nv, m.nv))

    @property
    def model(self):
        return self._model

    @property
    def link_shapes(self) -> Mapping[str, PartShape]:
        return dict(self._link_shapes)

    def arm_joint_limits(self) -> np.ndarray:
        """(7, 2): each arm joint's [lower, upper] position limit, rad."""
        m = self._model
        return np.array([m.jnt_range[int(m.joint(j).id)] for j in ARM_JOINTS])

    @property
    def part_names(self) -> tuple[str, ...]:
        return (*self._gripper, *self._link_shapes)

    def _forward(self, q_arm, q_gripper, *, inertia: bool = True) -> None:
        mujoco, m, d = self._mujoco, self._model, self._data
        d.qpos[self._qpos_arm] = q_arm
        d.qpos[self._qpos_fingers] = q_gripper
        mujoco.mj_kinematics(m, d)
        self._has_inertia = inertia
        if inertia:
            mujoco.mj_comPos(m, d)
            # The joint-space mass matrix qM: mj_makeM (MuJoCo >= 3.3) or mj_crb (earlier).
            getattr(mujoco, "mj_makeM", mujoco.mj_crb)(m, d)

    def end_effector_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(p_WE, R_WE) at the last configuration given to `parts`."""
        return (
            self._data.site_xpos[self._site].copy(),
            self._data.site_xmat[self._site].reshape(3, 3).copy(),
        )

    def _ensure_dynamics(self) -> None:
        """Jacobians and the mass matrix need mj_comPos and mj_makeM, which a configuration
        forwarded for kinematics only (`parts(..., arm=False)`) did not run."""
        if not self._has_inertia:
            self._forward(self._data.qpos[self._qpos_arm], self._data.qpos[self._qpos_fingers])

    def end_effector_jacobian(self) -> np.ndarray:
        """J (6, 7): [v; w] of E per arm joint velocity, at the last configuration."""
        self._ensure_dynamics()
        self._mujoco.mj_jacSite(self._model, self._data, self._jacp, self._jacr, self._site)
        return np.vstack([self._jacp[:, self._dof_arm], self._jacr[:, self._dof_arm]])

    def end_effector_min_singular_value(self) -> float:
        """The smallest singular value of E's Jacobian at the last configuration [m per rad, the
        rotation rows scaled by 1 m]: the distance from a singularity, compared with
        SINGULAR_VALUE_FLOOR."""
        return float(np.linalg.svd(self.end_effector_jacobian(), compute_uv=False)[-1])

    def arm_mass_matrix(self) -> np.ndarray:
        """M (7, 7): the arm's block of the joint-space mass matrix, as the OSC reads it."""
        self._ensure_dynamics()
        self._mujoco.mj_fullM(self._model, self._M, self._data.qM)
        return self._M[np.ix_(self._dof_arm, self._dof_arm)].copy()

    def joint_step_map(self, J=None) -> np.ndarray:
        """Jbar (7, 6): joint motion per end-effector motion, M^-1 J^T (J M^-1 J^T)^-1 (J: E's
        Jacobian, if already evaluated at the last configuration)."""
        if J is None:
            J = self.end_effector_jacobian()
        M_inv_Jt = np.linalg.solve(self.arm_mass_matrix(), J.T)
        return M_inv_Jt @ np.linalg.inv(J @ M_inv_Jt)

    def tracked(self, q_arm, q_gripper, step, *, substeps: int = 10) -> np.ndarray:
        """The arm's joint positions after it tracks the end-effector motion `step` = [dc;
        dtheta] as the OSC's kinematic model says (dq = Jbar dx), integrated in `substeps`
        re-linearised pieces: a kinematic stand-in for the controller, for closed-loop tests."""
        q = _finite_vector(q_arm, 7, "the arm joint positions").copy()
        q_gripper = _finite_vector(q_gripper, 2, "the finger joint positions")
        piece = np.asarray(step, dtype=float) / substeps
        for _ in range(substeps):
            self._forward(q, q_gripper)
            q += self.joint_step_map() @ piece
        return q

    def parts(self, q_arm, q_gripper, *, arm: bool = True) -> tuple[RobotPart, ...]:
        """The body parts in W at joint positions q_arm (7,) and finger positions q_gripper (2,):
        the gripper's, then (with `arm`) the links'. ValueError for non-finite input."""
        q_arm = _finite_vector(q_arm, 7, "the arm joint positions")
        q_gripper = _finite_vector(q_gripper, 2, "the finger joint positions")
        self._forward(q_arm, q_gripper, inertia=arm)
        p_WE, R_WE = self.end_effector_pose()
        parts = list(gripper_parts(p_WE, R_WE, q_gripper, self._gripper))
        if not arm:
            return tuple(parts)
        J = self.end_effector_jacobian()
        Jbar = self.joint_step_map(J)
        near_singular = np.linalg.svd(J, compute_uv=False)[-1] < SINGULAR_VALUE_FLOOR
        margin = self._singular_link_margin if near_singular else self._link_margin
        for name, shape in self._link_shapes.items():
            body = self._link_bodies[name]
            R_WB = self._data.xmat[body].reshape(3, 3)
            c = self._data.xpos[body] + R_WB @ np.array(shape.p_FC)
            self._mujoco.mj_jac(self._model, self._data, self._jacp, self._jacr, c, body)
            J_C = np.vstack([self._jacp[:, self._dof_arm], self._jacr[:, self._dof_arm]])
            semi_axes = np.array(shape.semi_axes) + margin
            parts.append(RobotPart(name, Ellipsoid(c, R_WB @ shape.R_FC, semi_axes), J_C @ Jbar))
        return tuple(parts)

    def link_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(p_WB, R_WB) of each link body at the last configuration."""
        return {
            name: (self._data.xpos[b].copy(), self._data.xmat[b].reshape(3, 3).copy())
            for name, b in self._link_bodies.items()
        }


@functools.lru_cache(maxsize=1)
def panda_model():
    """The robot alone (robosuite's Panda arm with its Panda gripper, no mount or scene) as an
    MjModel: for tests and benchmarks that need the arm's kinematics without a LIBERO scene. Its
    world frame is the robot's base frame."""
    ensure_libero_offline()
    # lazy: robosuite takes seconds to import
    import mujoco
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.robots import Panda

    robot = Panda(idn=0)
    robot.add_gripper(gripper_factory("PandaGripper", idn=0))
    model = robot.get_model(mode="mujoco")
    # The robot's XML alone lacks the scene's <compiler angle="radian">, so its hinge ranges
    # were read as degrees (poses and axes are not angles there: the kinematics are the same).
    hinges = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    model.jnt_range[hinges] = np.degrees(model.jnt_range[hinges])
    return model


PANDA_HOME_Q = (0.0, 0.196, 0.0, -2.618, 0.0, 2.942, 0.785)
"""robosuite's Panda initial joint positions (its `init_qpos`), rad."""
