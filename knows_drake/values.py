"""Value types every layer shares: LIBERO's action and camera conventions, poses, camera
intrinsics and extrinsics, robot contacts, and a read-only mapping Drake can copy.

Depends on nothing in the project but the geometry kernels, so that perception, attention, the
filter and the scene all speak the same types without importing each other. Conventions (frames,
image orientation, depth) are those documented in `knows_drake.sim.libero_scene`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from knows_drake.geometry.camera import back_project
from knows_drake.geometry.ellipsoid import Ellipsoid

ACTION_SIZE = 7
"""Delta end-effector action: 3 translation, 3 axis-angle rotation, gripper (-1 open, +1 close)."""
GRIPPER_INDEX = 6

CONTROL_PERIOD = 0.05
"""LIBERO's control period in seconds (20 Hz, 25 physics substeps of 2 ms)."""

AGENTVIEW = "agentview"
WRIST = "robot0_eye_in_hand"
CAMERA_NAMES = (AGENTVIEW, WRIST)


def _frozen(array, dtype=np.float64) -> np.ndarray:
    array = np.array(array, dtype=dtype)  # always a copy: never a view into MjData
    array.flags.writeable = False
    return array


class FrozenMapping(Mapping):
    """A read-only mapping that, unlike MappingProxyType, can be copied and pickled.

    Drake's Value[object] deep-copies the values it holds; an immutable mapping copies as itself.
    """

    __slots__ = ("_items",)

    def __init__(self, items=()):
        object.__setattr__(self, "_items", dict(items))

    def __getitem__(self, key):
        return self._items[key]

    def __iter__(self) -> Iterator:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __setattr__(self, name, value):
        raise AttributeError("FrozenMapping is read-only")

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return FrozenMapping, (self._items,)

    def __repr__(self) -> str:
        return f"FrozenMapping({self._items!r})"


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform X_AB: `translation` p_AB (3,) and `rotation` R_AB (3, 3), read-only."""

    translation: np.ndarray
    rotation: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "translation", _frozen(self.translation).reshape(3))
        object.__setattr__(self, "rotation", _frozen(self.rotation).reshape(3, 3))

    @classmethod
    def from_matrix(cls, X_AB) -> Pose:
        X_AB = np.asarray(X_AB, dtype=float)
        if X_AB.shape != (4, 4):
            raise ValueError(f"a pose matrix must be 4x4, got shape {X_AB.shape}")
        return cls(X_AB[:3, 3], X_AB[:3, :3])

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        X = np.eye(4)
        X[:3, :3] = self.rotation
        X[:3, 3] = self.translation
        return X

    def transform(self, p_B) -> np.ndarray:
        """p_A for points p_B given as (3,) or (N, 3)."""
        return np.asarray(p_B, dtype=float) @ self.rotation.T + self.translation


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """Intrinsics and world pose of one camera at one step (conventions: see module docstring)."""

    name: str
    width: int
    height: int
    fovy_deg: float
    K: np.ndarray  # 3x3 pinhole matrix, pixel centres at integer (u, v)
    X_WC: Pose  # OpenCV / Drake optical frame: +x right, +y down, +z forward
    X_WC_gl: Pose  # MuJoCo / OpenGL camera frame: +x right, +y up, looks along -z
    near: float  # clip distances, metres
    far: float

    def __post_init__(self):
        object.__setattr__(self, "K", _frozen(self.K).reshape(3, 3))

    def back_project(self, u, v, depth) -> np.ndarray:
        """World points p_W (N, 3) seen at pixels (u = column, v = row) with z-depth `depth`."""
        return back_project(self.K, self.X_WC.rotation, self.X_WC.translation, u, v, depth)


@dataclass(frozen=True)
class Contact:
    """One active MuJoCo contact between the robot (arm or gripper) and a BDDL object."""

    robot_geom: str
    robot_part: str  # "robot" (arm, mount) or "gripper"
    object_name: str  # BDDL name of the movable object or fixture
    object_geom: str
    distance: float  # signed distance, metres (negative: penetration)
    p_W: tuple[float, float, float]  # contact point


ROBOT_BODIES = ("end_effector", "gripper", "arm")
"""The robot bodies the safety filter can protect: the one end-effector ellipsoid (the paper's),
the gripper's hand and fingers, or the gripper and the arm links (knows_drake.sim.robot_body)."""


@dataclass(frozen=True, eq=False)
class RobotPart:
    """One ellipsoid of the robot body that the safety filter keeps away from obstacles.

    name: the part ("hand", "finger1", "link5", ...). ellipsoid: where it is now, in W.
    J_PE: (6, 6) its motion over one step per commanded end-effector motion,
    [dc_C; dtheta_C] = J_PE [dc_E; dtheta_E] (world frame; c_C the ellipsoid's centre, dtheta_E
    about E's origin, dtheta_C the ellipsoid's own rotation), to first order.
    p_EC, R_EC: for a part rigidly attached to E, the ellipsoid's pose in E, so that its motion
    can be followed exactly (None for parts that move through the arm's joints).
    """

    name: str
    ellipsoid: Ellipsoid
    J_PE: np.ndarray
    p_EC: np.ndarray | None = None
    R_EC: np.ndarray | None = None

    def __post_init__(self):
        J_PE = _frozen(self.J_PE)
        if J_PE.shape != (6, 6):
            raise ValueError(f"RobotPart J_PE must have shape (6, 6), got {J_PE.shape}")
        object.__setattr__(self, "J_PE", J_PE)
        if (self.p_EC is None) != (self.R_EC is None):
            raise ValueError("RobotPart: give both p_EC and R_EC, or neither")
        if self.p_EC is not None:
            object.__setattr__(self, "p_EC", _frozen(self.p_EC).reshape(3))
            object.__setattr__(self, "R_EC", _frozen(self.R_EC).reshape(3, 3))

    @property
    def rigid(self) -> bool:
        """Whether the part is rigidly attached to the end effector."""
        return self.p_EC is not None


def rigid_part(name: str, ellipsoid: Ellipsoid, p_WE, R_WE) -> RobotPart:
    """A part rigidly attached to E: its centre moves by dc_E + dtheta_E x (c_C - p_WE)."""
    p_WE, R_WE = np.asarray(p_WE, dtype=float), np.asarray(R_WE, dtype=float)
    x, y, z = np.asarray(ellipsoid.center, dtype=float) - p_WE
    J_PE = np.eye(6)
    J_PE[:3, 3:] = [[0.0, z, -y], [-z, 0.0, x], [y, -x, 0.0]]  # -[r]x
    p_EC = R_WE.T @ (ellipsoid.center - p_WE)
    return RobotPart(name, ellipsoid, J_PE, p_EC, R_WE.T @ ellipsoid.rotation)


@dataclass(frozen=True, eq=False)
class RobotBody:
    """The robot body the safety filter protects at one step: its parts, or, when its inputs
    were unusable (non-finite joint positions), no parts and the reason (the filter stops)."""

    parts: tuple[RobotPart, ...] = ()
    invalid_reason: str = ""
