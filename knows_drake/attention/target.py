"""The attention target estimator (KNOWS sections 3.3-3.4): which tracked object the policy is
reaching for, from where one attention head looks.

Each policy-inference frame brings a g x g attention grid over the agent-view image patches (one
head's action-query x vision-key softmax probabilities, averaged over action queries), the
tracked ellipsoids and the camera. Per frame:

1. `project_ellipsoids`: each ellipsoid's exact silhouette. The rays from the camera centre O
   that meet an ellipsoid form a quadric cone, so pixel x = (u, v, 1) sees it iff
   disc(x) = (l.x)^2 - k x^T S x >= 0 (the ray's entry/exit quadratic has real roots) and
   l.x < 0 (they lie in front of O: the cone's other nappe points away). The bounding box of the
   outline (a conic) comes from its dual, `K (Q_C - c_C c_C^T) K^T`. Ellipsoids behind the camera
   or containing its centre are marked, not projected.
2. `rasterise_silhouette` / `rasterise_scene`: pixel centres (integer u = column, v = row, the
   convention of knows_drake.geometry.camera.back_project) inside the outline, and the z-depth
   of each ray's entry point, t = k / (-l.x + sqrt(disc)) (the stable root).
3. `patch_coverage`: c_i(r, c), the fraction of patch (r, c)'s pixels in object i's mask (pixel
   row v lies in patch row floor(v g / H)). Overlapping masks each keep their share.
4. `unoccluded_areas`: alpha_i, the fraction of the image where object i is the front-most
   ellipsoid. Depth order is per pixel, by the z-depth of the ray's entry point (a z-buffer,
   what a renderer does): ordering by centre depth misorders overlapping objects of different
   sizes (a cup standing on a plate whose centre is nearer the camera).
5. `attention_mass`: m_i = sum_rc grid(r, c) c_i(r, c).
6. Over the last `window` frames, M_i = sum m_i, A_i = sum alpha_i, the density
   d_i = M_i A_i^beta (0 for objects whose mean area is below `min_area`), and `select_target`:
   the argmax when the margin d_(1) - d_(2) clears `delta`, else no target (abstain).

Obstacles are every tracked object except the target; without a confident target, all are.

Speed: `project_ellipsoids` and `rasterise_scene` are compiled (numba, cached on disk; the first
call in a fresh checkout compiles for a few seconds); `rasterise_scene` fuses steps 2-4 in one
pass over each object's bounding box with a shared z-buffer. A whole `update` takes about
0.2-0.4 ms for 5-10 objects at 128-224 px on one CPU core (benchmarks/target_latency.py).
`project_ellipsoids_reference`, `rasterise_silhouette`, `patch_coverage` and `unoccluded_areas`
are the readable numpy versions they are tested against.

State is immutable (`TargetEstimatorState`) and `step(config, state, ...)` is a pure function,
so a Drake system can keep the state in its Context; `AttentionTargetEstimator` wraps it for
framework-free use.

The grid must be in the orientation of the image that `CameraInfo` describes (row 0 at the
top). robosuite's observations are that image flipped vertically: a grid from a policy fed
robosuite images must be flipped back (`grid[::-1]`) before it reaches the estimator.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from knows_drake.geometry import Ellipsoid
from knows_drake.values import CameraInfo, FrozenMapping

_NEGATIVE_TOLERANCE = 1e-6  # grid entries down to -this are rounding noise, clipped to 0


# ----------------------------------------------------------------------------- configuration


class Margin(enum.StrEnum):
    RELATIVE = "relative"  # d_(1) - d_(2) >= delta * d_(1): invariant to the scale of d
    ABSOLUTE = "absolute"  # d_(1) - d_(2) >= delta, in the units of M A^beta


@dataclass
class TargetEstimatorConfig:
    """Target estimator parameters (YAML-loadable: pydrake.common.yaml.yaml_load_typed).

    The defaults are the best of benchmarks/target_accuracy.py's grid by correct - 2 x obstacle
    answers (benchmarks/RESULTS.md, "The attention target estimator"): a longer window and a wide
    margin halve the dangerous answers (an obstacle named as the target) at the price of
    abstaining, which is safe.

    Attributes:
        window: K, the frames whose masses and areas are summed.
        beta: the area exponent of the density d = M A^beta. beta < 0 favours small objects
            that draw the same attention mass (attention on a small object is more telling
            than the same mass spread over a large one); beta = 0 ranks by mass alone.
        delta: the margin the best density must clear over the runner-up, read per `margin`.
        margin: "relative" (default): target iff d_(1) - d_(2) >= delta d_(1), delta in [0, 1]
            (a ratio: independent of grid scale, image size and area units); "absolute":
            d_(1) - d_(2) >= delta. An exact tie never names a target.
        grid_size: g, the attention grid's side (16 for the agent-view camera).
        min_frames: frames in the window before a target may be named (0: the full window).
        min_area: the mean unoccluded image fraction (A / frames in the window) below which an
            object's density is 0: with beta < 0 a sliver of an almost hidden object would
            otherwise get an unbounded density.
        grid_sum_tolerance: how far above 1 the grid's sum may be (low-precision softmax) before
            the frame is rejected as not a probability grid.
    """

    window: int = 10
    beta: float = -0.5
    delta: float = 0.5
    margin: str = "relative"
    grid_size: int = 16
    min_frames: int = 0
    min_area: float = 1e-4
    grid_sum_tolerance: float = 0.05

    def __post_init__(self):
        for name in ("window", "grid_size", "min_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value:
                raise ValueError(f"TargetEstimatorConfig.{name} must be an integer, got {value}")
        if self.window < 1:
            raise ValueError(f"TargetEstimatorConfig.window must be at least 1, got {self.window}")
        if self.grid_size < 1:
            raise ValueError(
                f"TargetEstimatorConfig.grid_size must be at least 1, got {self.grid_size}"
            )
        if not 0 <= self.min_frames <= self.window:
            raise ValueError(
                f"TargetEstimatorConfig.min_frames must lie in [0, window = {self.window}], "
                f"got {self.min_frames}"
            )
        if not math.isfinite(self.beta):
            raise ValueError(f"TargetEstimatorConfig.beta must be finite, got {self.beta}")
        try:
            margin = Margin(self.margin)
        except ValueError:
            raise ValueError(
                f"TargetEstimatorConfig.margin must be one of {[m.value for m in Margin]}, "
                f"got {self.margin!r}"
            ) from None
        if margin is Margin.RELATIVE and not 0 <= self.delta <= 1:
            raise ValueError(
                f"TargetEstimatorConfig.delta must lie in [0, 1] for a relative margin, "
                f"got {self.delta}"
            )
        if not (math.isfinite(self.delta) and self.delta >= 0):
            raise ValueError(
                f"TargetEstimatorConfig.delta must be finite and non-negative, got {self.delta}"
            )
        if not (math.isfinite(self.min_area) and 0 <= self.min_area < 1):
            raise ValueError(
                f"TargetEstimatorConfig.min_area must lie in [0, 1), got {self.min_area}"
            )
        if not (math.isfinite(self.grid_sum_tolerance) and self.grid_sum_tolerance >= 0):
            raise ValueError("TargetEstimatorConfig.grid_sum_tolerance must be non-negative")

    @property
    def frames_needed(self) -> int:
        return self.min_frames or self.window


# ----------------------------------------------------------------------------- 1. projection


class Visibility(enum.Enum):
    IN_VIEW = "in view"  # its outline's bounding box meets the image
    CAMERA_INSIDE = "the camera centre is inside the ellipsoid"
    BEHIND_CAMERA = "behind the camera"
    OUTSIDE_VIEW = "outside the field of view"


@dataclass(frozen=True, eq=False)
class Silhouettes:
    """The image outlines of n ellipsoids (see the module docstring, step 1).

    Pixel x = (u, v, 1) sees ellipsoid i iff (l[i].x)^2 - k[i] x^T S[i] x >= 0 and l[i].x < 0.

    Attributes:
        S: (n, 3, 3) K^-T Q_C^-1 K^-1, with Q_C the shape matrix in the camera frame.
        l: (n, 3) K^-T Q_C^-1 (O - c)_C.
        k: (n,) (O - c)^T Q^-1 (O - c) - 1, positive when the camera is outside.
        boxes: (n, 4) int64 pixel ranges [u0, u1) x [v0, v1) that hold the outline, clipped to
            the image; empty for objects not IN_VIEW.
        status: per object.
    """

    S: np.ndarray
    l: np.ndarray  # noqa: E741 - the paper's name for the linear term
    k: np.ndarray
    boxes: np.ndarray
    status: tuple[Visibility, ...]

    def __len__(self) -> int:
        return len(self.status)


def _camera_arrays(camera: CameraInfo, grid_size: int):
    """(height, width, K, R_WC, p_WC) after checking the camera against the grid."""
    try:
        width, height = int(camera.width), int(camera.height)
        K = np.array(camera.K, dtype=float)  # writable copies: one numba signature
        R_WC = np.array(camera.X_WC.rotation, dtype=float)
        p_WC = np.array(camera.X_WC.translation, dtype=float)
    except (AttributeError, TypeError, ValueError) as error:
        raise ValueError(f"camera must be a CameraInfo: {error}") from None
    if width < grid_size or height < grid_size:
        raise ValueError(
            f"camera {camera.name!r} image {width} x {height} is smaller than the "
            f"{grid_size} x {grid_size} attention grid"
        )
    if K.shape != (3, 3) or R_WC.shape != (3, 3) or p_WC.shape != (3,):
        raise ValueError(f"camera {camera.name!r}: K and X_WC must be 3x3, 3x3 and 3")
    if not (np.isfinite(K.sum()) and np.isfinite(R_WC.sum()) and np.isfinite(p_WC.sum())):
        raise ValueError(f"camera {camera.name!r}: non-finite intrinsics or pose")
    pinhole = K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1
    if not (pinhole and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"camera {camera.name!r}: K is not a pinhole matrix: {K.tolist()}")
    return height, width, K, R_WC, p_WC


_STATUS_CODES = (
    Visibility.IN_VIEW,
    Visibility.CAMERA_INSIDE,
    Visibility.BEHIND_CAMERA,
    Visibility.OUTSIDE_VIEW,
)


@numba.njit(cache=True, nogil=True)
def _root_range(a, b, c, size):
    """Integer pixel range [lo, hi) holding the real roots x of a x^2 - 2 b x + c = 0 (a < 0),
    clipped to [0, size)."""
    root = np.sqrt(max(b * b - a * c, 0.0))
    x1, x2 = (b - root) / a, (b + root) / a
    lo = min(max(np.floor(min(x1, x2)), 0.0), size)
    hi = min(max(np.floor(max(x1, x2)) + 1.0, 0.0), size)
    return int(lo), int(hi)


@numba.njit(cache=True, nogil=True)
def _congruence(A, d, B, out):
    """out = A diag(d) B^T for 3x3 A, B and a 3-vector d, by loops: numba's array expressions,
    `@`, np.outer and slice assignment each take seconds to compile, for no speed at 3x3."""
    for r in range(3):
        for c in range(3):
            out[r, c] = (
                A[r, 0] * d[0] * B[c, 0] + A[r, 1] * d[1] * B[c, 1] + A[r, 2] * d[2] * B[c, 2]
            )


@numba.njit(cache=True, nogil=True)
def _project_kernel(centres, rotations, semi_axes, K, R_WC, p_WC, height, width):
    """`project_ellipsoids_reference` compiled, one ellipsoid at a time."""
    n = centres.shape[0]
    S = np.zeros((n, 3, 3))
    lin = np.zeros((n, 3))
    k = np.zeros(n)
    boxes = np.zeros((n, 4), np.int64)
    status = np.zeros(n, np.int64)
    ones = np.ones(3)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    K_inv_T = np.zeros((3, 3))  # the inverse of the upper-triangular K, transposed
    K_inv_T[0, 0], K_inv_T[1, 0] = 1 / fx, -s / (fx * fy)
    K_inv_T[2, 0], K_inv_T[1, 1] = (s * cy - cx * fy) / (fx * fy), 1 / fy
    K_inv_T[2, 1], K_inv_T[2, 2] = -cy / fy, 1.0
    R_CE = np.zeros((3, 3))
    p_CE = np.zeros(3)
    a2 = np.zeros(3)
    a2_inv = np.zeros(3)
    Q_C = np.zeros((3, 3))
    Q_C_inv = np.zeros((3, 3))
    M = np.zeros((3, 3))
    for i in range(n):
        for r in range(3):
            a2[r] = semi_axes[i, r] ** 2
            a2_inv[r] = 1.0 / a2[r]
            p_CE[r] = 0.0
            for c in range(3):  # R_CE = R_WC^T R_WE, p_CE = R_WC^T (p_WE - p_WC)
                p_CE[r] += R_WC[c, r] * (centres[i, c] - p_WC[c])
                R_CE[r, c] = 0.0
                for m in range(3):
                    R_CE[r, c] += R_WC[m, r] * rotations[i, m, c]
        _congruence(R_CE, a2, R_CE, Q_C)
        _congruence(R_CE, a2_inv, R_CE, Q_C_inv)
        k[i] = -1.0
        for r in range(3):  # Q^-1 (O - c), with O - c = -p_CE; l = K^-T Q^-1 (O - c)
            q = -(Q_C_inv[r, 0] * p_CE[0] + Q_C_inv[r, 1] * p_CE[1] + Q_C_inv[r, 2] * p_CE[2])
            k[i] -= p_CE[r] * q
            for c in range(3):
                lin[i, c] += K_inv_T[c, r] * q
        _congruence(K_inv_T, ones, Q_C_inv, M)  # K^-T Q^-1
        _congruence(M, ones, K_inv_T, S[i])  # K^-T Q^-1 K^-1
        z_centre, z_reach = p_CE[2], np.sqrt(Q_C[2, 2])
        if not k[i] > 0.0:
            status[i] = 1
        elif z_centre + z_reach <= 0.0:
            status[i] = 2
        elif z_centre - z_reach <= 0.0:  # straddles the camera plane: exact test, whole image
            boxes[i, 1], boxes[i, 3] = width, height
        else:
            for r in range(3):  # the dual conic K (Q_C - p_CE p_CE^T) K^T
                for c in range(3):
                    Q_C[r, c] -= p_CE[r] * p_CE[c]
            _congruence(K, ones, Q_C, M)
            dual = Q_C  # reused: Q_C is not needed any more
            _congruence(M, ones, K, dual)
            boxes[i, 0], boxes[i, 1] = _root_range(dual[2, 2], dual[0, 2], dual[0, 0], width)
            boxes[i, 2], boxes[i, 3] = _root_range(dual[2, 2], dual[1, 2], dual[1, 1], height)
            if boxes[i, 0] >= boxes[i, 1] or boxes[i, 2] >= boxes[i, 3]:
                status[i] = 3
                for c in range(4):
                    boxes[i, c] = 0
    return S, lin, k, boxes, status


def _project(centres, rotations, semi_axes, K, R_WC, p_WC, height, width) -> Silhouettes:
    S, lin, k, boxes, codes = _project_kernel(
        centres, rotations, semi_axes, K, R_WC, p_WC, height, width
    )
    return Silhouettes(S, lin, k, boxes, tuple(_STATUS_CODES[c] for c in codes.tolist()))


def _stacked(centres, rotations, semi_axes):
    # Fresh writable copies: numba compiles once per array type, read-only arrays included.
    return (
        np.array(centres, dtype=float).reshape(-1, 3),
        np.array(rotations, dtype=float).reshape(-1, 3, 3),
        np.array(semi_axes, dtype=float).reshape(-1, 3),
    )


def project_ellipsoids(
    centres: np.ndarray, rotations: np.ndarray, semi_axes: np.ndarray, camera: CameraInfo
) -> Silhouettes:
    """The silhouettes of n ellipsoids given as stacked centres p_WE (n, 3), rotations R_WE
    (n, 3, 3) and semi-axes (n, 3), seen by `camera` (compiled)."""
    height, width, K, R_WC, p_WC = _camera_arrays(camera, 1)
    return _project(*_stacked(centres, rotations, semi_axes), K, R_WC, p_WC, height, width)


def project_ellipsoids_reference(
    centres: np.ndarray, rotations: np.ndarray, semi_axes: np.ndarray, camera: CameraInfo
) -> Silhouettes:
    """`project_ellipsoids` in vectorised numpy, the readable reference."""
    centres, rotations, semi_axes = _stacked(centres, rotations, semi_axes)
    height, width, K, R_WC, p_WC = _camera_arrays(camera, 1)
    K_inv = np.linalg.inv(K)

    R_CE = np.einsum("ji,njk->nik", R_WC, rotations)
    p_CE = (centres - p_WC) @ R_WC  # each row R_CW (c - p_WC)
    Q_C = np.einsum("nij,nj,nkj->nik", R_CE, semi_axes**2, R_CE)
    Q_C_inv = np.einsum("nij,nj,nkj->nik", R_CE, semi_axes**-2.0, R_CE)
    p_EC = -p_CE  # the camera centre O relative to the ellipsoid's centre
    Q_inv_o = np.einsum("nij,nj->ni", Q_C_inv, p_EC)
    k = np.einsum("ni,ni->n", p_EC, Q_inv_o) - 1.0
    S = K_inv.T @ Q_C_inv @ K_inv
    lin = Q_inv_o @ K_inv

    # z-extent of each ellipsoid in the camera frame: its support along the optical axis.
    z_centre, z_reach = p_CE[:, 2], np.sqrt(Q_C[:, 2, 2])
    in_front = z_centre - z_reach > 0.0  # wholly in front: the outline is a bounded ellipse
    dual = K @ (Q_C - p_CE[:, :, None] * p_CE[:, None, :]) @ K.T
    boxes = np.zeros((len(k), 4), np.int64)
    status = []
    for i in range(len(k)):
        if not k[i] > 0.0:
            status.append(Visibility.CAMERA_INSIDE)
            continue
        if z_centre[i] + z_reach[i] <= 0.0:
            status.append(Visibility.BEHIND_CAMERA)
            continue
        if in_front[i]:
            boxes[i, :2] = _root_range(dual[i, 2, 2], dual[i, 0, 2], dual[i, 0, 0], width)
            boxes[i, 2:] = _root_range(dual[i, 2, 2], dual[i, 1, 2], dual[i, 1, 1], height)
        else:
            boxes[i] = (0, width, 0, height)
        if boxes[i, 0] >= boxes[i, 1] or boxes[i, 2] >= boxes[i, 3]:
            status.append(Visibility.OUTSIDE_VIEW)
            boxes[i] = 0
        else:
            status.append(Visibility.IN_VIEW)
    return Silhouettes(S, lin, k, boxes, tuple(status))


def project_ellipsoid(ellipsoid: Ellipsoid, camera: CameraInfo) -> Silhouettes:
    """`project_ellipsoids` for one ellipsoid."""
    return project_ellipsoids(
        ellipsoid.center[None], ellipsoid.rotation[None], ellipsoid.semi_axes[None], camera
    )


# ----------------------------------------------------------------------------- 2-4. reference


def rasterise_silhouette(
    silhouettes: Silhouettes, index: int, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Object `index`'s mask (H, W) bool and the z-depth of each masked ray's entry point
    (H, W), +inf outside the mask. Vectorised reference for `rasterise_scene`."""
    mask = np.zeros((height, width), dtype=bool)
    depth = np.full((height, width), np.inf)
    if silhouettes.status[index] is not Visibility.IN_VIEW:
        return mask, depth
    u0, u1, v0, v1 = silhouettes.boxes[index]
    v, u = np.mgrid[v0:v1, u0:u1].astype(float)
    x = np.stack([u, v, np.ones_like(u)], axis=-1)
    lx = x @ silhouettes.l[index]
    qd = np.einsum("...i,ij,...j->...", x, silhouettes.S[index], x)
    disc = lx * lx - silhouettes.k[index] * qd
    hit = (disc >= 0.0) & (lx < 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = silhouettes.k[index] / (-lx + np.sqrt(disc))
    mask[v0:v1, u0:u1] = hit
    depth[v0:v1, u0:u1] = np.where(hit, t, np.inf)
    return mask, depth


@functools.lru_cache(maxsize=16)
def patch_index_maps(height: int, width: int, grid_size: int):
    """(row_patch (H,), col_patch (W,), patch_pixels (g, g)): pixel row v lies in patch row
    floor(v g / H), so patch r covers rows [r H / g, (r + 1) H / g). Read-only, cached."""
    row_patch = (np.arange(height) * grid_size) // height
    col_patch = (np.arange(width) * grid_size) // width
    pixels = np.outer(np.bincount(row_patch, minlength=grid_size), np.bincount(col_patch))
    pixels = pixels.astype(float)
    for array in (row_patch, col_patch, pixels):
        array.flags.writeable = False
    return row_patch, col_patch, pixels


def patch_coverage(mask: np.ndarray, grid_size: int) -> np.ndarray:
    """c(r, c): the fraction of patch (r, c)'s pixels inside `mask` (H, W), as (g, g)."""
    mask = np.asarray(mask, dtype=bool)
    row_patch, col_patch, pixels = patch_index_maps(*mask.shape, grid_size)
    v, u = np.nonzero(mask)
    counts = np.bincount(
        row_patch[v] * grid_size + col_patch[u], minlength=grid_size * grid_size
    ).reshape(grid_size, grid_size)
    return counts / pixels


def unoccluded_areas(depths: Sequence[np.ndarray]) -> np.ndarray:
    """alpha_i: the fraction of the image where object i's entry depth is the smallest
    (`depths`: per object (H, W), +inf where it is not seen)."""
    if len(depths) == 0:
        return np.zeros(0)
    stacked = np.stack(depths)
    front = np.argmin(stacked, axis=0)
    seen = np.isfinite(np.min(stacked, axis=0))
    counts = np.bincount(front[seen], minlength=len(depths))
    return counts / stacked[0].size


def attention_mass(grid: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """m_i = sum_rc grid(r, c) c_i(r, c), for coverage (g, g) or (n, g, g)."""
    return np.einsum("...ij,ij->...", coverage, grid)


# ----------------------------------------------------------------------------- 2-4. fused


@numba.njit(cache=True, nogil=True)
def _rasterise_kernel(S, lin, k, boxes, height, width, row_patch, col_patch, grid_size):
    """Per object the pixel count in every patch, the front-most pixel count, and the label
    image (-1: no object), by one pass over each object's box with a shared z-buffer."""
    n = S.shape[0]
    counts = np.zeros((n, grid_size, grid_size), np.int64)
    areas = np.zeros(n, np.int64)
    depth = np.full((height, width), np.inf)
    labels = np.full((height, width), -1, np.int32)
    for i in range(n):
        u0, u1, v0, v1 = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
        s00, s01, s02 = S[i, 0, 0], S[i, 0, 1], S[i, 0, 2]
        s11, s12, s22 = S[i, 1, 1], S[i, 1, 2], S[i, 2, 2]
        l0, l1, l2 = lin[i, 0], lin[i, 1], lin[i, 2]
        ki = k[i]
        for v in range(v0, v1):
            r = row_patch[v]
            q1 = 2.0 * (s01 * v + s02)  # x^T S x = (s00 u + q1) u + q0 along this row
            q0 = (s11 * v + 2.0 * s12) * v + s22
            lv = l1 * v + l2
            for u in range(u0, u1):
                lx = l0 * u + lv
                if lx >= 0.0:  # the cone's other nappe: behind the camera
                    continue
                disc = lx * lx - ki * ((s00 * u + q1) * u + q0)
                if disc < 0.0:
                    continue
                counts[i, r, col_patch[u]] += 1
                t = ki / (-lx + np.sqrt(disc))  # entry z-depth, the stable root
                if t < depth[v, u]:
                    previous = labels[v, u]
                    if previous >= 0:
                        areas[previous] -= 1
                    areas[i] += 1
                    labels[v, u] = i
                    depth[v, u] = t
    return counts, areas, labels


@dataclass(frozen=True, eq=False)
class SceneRaster:
    """Steps 2-4 for n objects. coverage: (n, g, g) c_i; area: (n,) alpha_i (image fraction);
    pixels: (n,) mask pixel counts; labels: (H, W) the front-most object, -1 for none."""

    coverage: np.ndarray
    area: np.ndarray
    pixels: np.ndarray
    labels: np.ndarray


def rasterise_scene(
    silhouettes: Silhouettes, height: int, width: int, grid_size: int
) -> SceneRaster:
    """Coverage fractions and unoccluded areas of every silhouette, in one compiled pass."""
    row_patch, col_patch, pixels = patch_index_maps(height, width, grid_size)
    counts, areas, labels = _rasterise_kernel(
        np.ascontiguousarray(silhouettes.S),
        np.ascontiguousarray(silhouettes.l),
        np.ascontiguousarray(silhouettes.k),
        np.ascontiguousarray(silhouettes.boxes),
        height,
        width,
        row_patch,
        col_patch,
        grid_size,
    )
    return SceneRaster(
        coverage=counts / pixels,
        area=areas / float(height * width),
        pixels=counts.sum(axis=(1, 2)),
        labels=labels,
    )


# ----------------------------------------------------------------------------- 5. window


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One frame's per-object mass m_i and unoccluded area alpha_i (objects tracked then)."""

    mass: Mapping[str, float]
    area: Mapping[str, float]


@dataclass(frozen=True, eq=False)
class TargetEstimatorState:
    """The last `window` valid frames, oldest first. Immutable: copies share it."""

    frames: tuple[FrameRecord, ...] = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def window_totals(frames: Sequence[FrameRecord]) -> tuple[dict[str, float], dict[str, float]]:
    """M_i and A_i summed over `frames`; an object missing from a frame adds zero. Names are
    ordered newest frame first (then by each frame's own order)."""
    mass: dict[str, float] = {}
    area: dict[str, float] = {}
    for frame in reversed(frames):
        for name, value in frame.mass.items():
            mass[name] = mass.get(name, 0.0) + value
            area[name] = area.get(name, 0.0) + frame.area[name]
    return mass, area


def densities(
    mass: Mapping[str, float], area: Mapping[str, float], beta: float, min_area: float, frames: int
) -> dict[str, float]:
    """d_i = M_i A_i^beta; 0 for objects without mass or with a mean area below `min_area`."""
    result = {}
    for name, total_mass in mass.items():
        total_area = area[name]
        visible = total_area > 0.0 and total_area >= min_area * frames
        result[name] = float(total_mass * total_area**beta) if visible and total_mass > 0 else 0.0
    return result


def select_target(
    density: Mapping[str, float], config: TargetEstimatorConfig
) -> tuple[str | None, float, str]:
    """(target or None, margin, reason). The margin is (d_(1) - d_(2)) / d_(1) for a relative
    config, d_(1) - d_(2) for an absolute one (NaN without a positive density)."""
    ranked = sorted(density.items(), key=lambda item: item[1], reverse=True)
    if not ranked or ranked[0][1] <= 0.0:
        return None, math.nan, "no object has a positive attention density"
    best, d1 = ranked[0]
    if len(ranked) == 1:
        return best, 1.0 if config.margin == Margin.RELATIVE else d1, f"{best}: the only candidate"
    runner_up, d2 = ranked[1]
    gap = d1 - d2
    margin = gap / d1 if config.margin == Margin.RELATIVE else gap
    if gap > 0.0 and margin >= config.delta:
        return best, margin, f"{best}: margin {margin:.3g} >= {config.delta:g} over {runner_up}"
    return None, margin, f"{best} vs {runner_up}: margin {margin:.3g} < {config.delta:g}"


# ----------------------------------------------------------------------------- estimator


@dataclass(frozen=True, eq=False)
class TargetEstimate:
    """One frame's result.

    Attributes:
        target: the attended object, or None (abstained).
        abstained: target is None.
        reason: why this target, or why none.
        obstacles: every object given an ellipsoid this frame except the target, in input
            order.
        margin: see `select_target` (NaN without a positive density).
        frames: valid frames in the window (this one included when it was valid).
        frame_mass, frame_area, frame_density: m_i, alpha_i and m_i alpha_i^beta this frame.
        window_mass, window_area, density: M_i, A_i, d_i over the window.
        not_visible: why an object of this frame has no unoccluded area.
    """

    target: str | None
    reason: str
    obstacles: tuple[str, ...]
    margin: float = math.nan
    frames: int = 0
    frame_mass: Mapping[str, float] = field(default_factory=FrozenMapping)
    frame_area: Mapping[str, float] = field(default_factory=FrozenMapping)
    frame_density: Mapping[str, float] = field(default_factory=FrozenMapping)
    window_mass: Mapping[str, float] = field(default_factory=FrozenMapping)
    window_area: Mapping[str, float] = field(default_factory=FrozenMapping)
    density: Mapping[str, float] = field(default_factory=FrozenMapping)
    not_visible: Mapping[str, str] = field(default_factory=FrozenMapping)

    @property
    def abstained(self) -> bool:
        return self.target is None

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def _check_grid(grid, config: TargetEstimatorConfig) -> tuple[np.ndarray | None, str]:
    """The grid as float64, or None and what is wrong with its values. A wrong shape raises:
    that is a wiring error, not a bad frame."""
    g = config.grid_size
    grid = np.asarray(grid, dtype=float)
    if grid.shape != (g, g):
        raise ValueError(f"attention grid must have shape ({g}, {g}), got {grid.shape}")
    if not np.all(np.isfinite(grid)):
        return None, f"the attention grid has {int(np.sum(~np.isfinite(grid)))} non-finite values"
    lowest = float(grid.min())
    if lowest < -_NEGATIVE_TOLERANCE:
        return None, f"the attention grid has negative values (min {lowest:.3g})"
    total = float(grid.sum())
    if total > 1.0 + config.grid_sum_tolerance:
        return None, f"the attention grid sums to {total:.3g} > 1: not softmax probabilities"
    return np.maximum(grid, 0.0), ""


def _stack_objects(objects: Mapping[str, Ellipsoid | None]):
    """(all names, names with an ellipsoid, centres, rotations, semi-axes)."""
    if not isinstance(objects, Mapping):
        raise ValueError(f"objects must map names to Ellipsoids, got {type(objects).__name__}")
    names, present = [], []
    for name, ellipsoid in objects.items():
        if not isinstance(name, str):
            raise ValueError(f"object names must be strings, got {name!r}")
        if ellipsoid is not None and not isinstance(ellipsoid, Ellipsoid):
            raise ValueError(
                f"object {name!r} must be an Ellipsoid or None, got {type(ellipsoid).__name__}"
            )
        names.append(name)
        if ellipsoid is not None:
            present.append((name, ellipsoid))
    if not present:
        empty = np.zeros((0, 3))
        return names, [], empty, np.zeros((0, 3, 3)), empty
    return (
        names,
        [name for name, _ in present],
        np.array([e.center for _, e in present]),
        np.array([e.rotation for _, e in present]),
        np.array([e.semi_axes for _, e in present]),
    )


def _frozen_floats(names, values) -> FrozenMapping:
    return FrozenMapping(zip(names, (float(x) for x in values), strict=True))


def step(
    config: TargetEstimatorConfig,
    state: TargetEstimatorState,
    grid,
    objects: Mapping[str, Ellipsoid | None],
    camera: CameraInfo,
) -> tuple[TargetEstimatorState, TargetEstimate]:
    """One frame: the next state and the estimate (see the module docstring).

    Objects missing from `objects`, or mapped to None, add zero mass and area this frame. A
    grid of the wrong shape, a camera smaller than the grid or a malformed object raise
    ValueError; a grid with non-finite, negative or over-unity values gives an abstaining
    estimate and leaves the state as it was (the window holds the last valid frames).
    """
    height, width, K, R_WC, p_WC = _camera_arrays(camera, config.grid_size)
    grid, grid_problem = _check_grid(grid, config)
    names, present, centres, rotations, semi_axes = _stack_objects(objects)
    if grid is None:
        window_mass, window_area = window_totals(state.frames)
        return state, TargetEstimate(
            target=None,
            reason=f"invalid frame, not used: {grid_problem}",
            obstacles=tuple(present),
            frames=len(state.frames),
            window_mass=FrozenMapping(window_mass),
            window_area=FrozenMapping(window_area),
            density=FrozenMapping(
                densities(window_mass, window_area, config.beta, config.min_area, len(state.frames))
            ),
        )

    silhouettes = _project(centres, rotations, semi_axes, K, R_WC, p_WC, height, width)
    raster = rasterise_scene(silhouettes, height, width, config.grid_size)
    frame_mass = attention_mass(grid, raster.coverage)
    frame_area = raster.area
    not_visible = {}
    for i, name in enumerate(present):
        if silhouettes.status[i] is not Visibility.IN_VIEW:
            not_visible[name] = silhouettes.status[i].value
        elif raster.pixels[i] == 0:
            not_visible[name] = "no pixel centre inside its outline"
        elif frame_area[i] == 0:
            not_visible[name] = "fully occluded by other objects"
    present_set = set(present)
    absent = [name for name in names if name not in present_set]
    not_visible.update((name, "no ellipsoid") for name in absent)
    record_names = present + absent
    record = FrameRecord(
        mass=_frozen_floats(record_names, [*frame_mass, *np.zeros(len(absent))]),
        area=_frozen_floats(record_names, [*frame_area, *np.zeros(len(absent))]),
    )
    frames = (*state.frames, record)[-config.window :]
    window_mass, window_area = window_totals(frames)
    density = densities(window_mass, window_area, config.beta, config.min_area, len(frames))

    if not names:
        target, margin, reason = None, math.nan, "no tracked objects"
    elif len(frames) < config.frames_needed:
        target, margin = None, math.nan
        reason = f"warming up: {len(frames)} of {config.frames_needed} frames"
    else:
        target, margin, reason = select_target(density, config)
    with np.errstate(divide="ignore", invalid="ignore"):
        frame_density = np.where(
            (frame_area > 0) & (frame_mass > 0), frame_mass * frame_area**config.beta, 0.0
        )
    estimate = TargetEstimate(
        target=target,
        reason=reason,
        obstacles=tuple(name for name in present if name != target),
        margin=margin,
        frames=len(frames),
        frame_mass=record.mass,
        frame_area=record.area,
        frame_density=_frozen_floats(present, frame_density),
        window_mass=FrozenMapping(window_mass),
        window_area=FrozenMapping(window_area),
        density=FrozenMapping(density),
        not_visible=FrozenMapping(not_visible),
    )
    return TargetEstimatorState(frames), estimate


class AttentionTargetEstimator:
    """`step` with its state kept here: `update` each policy-inference frame, `reset` per
    episode."""

    def __init__(self, config: TargetEstimatorConfig | None = None):
        self.config = config or TargetEstimatorConfig()
        self.state = TargetEstimatorState()

    def reset(self) -> None:
        self.state = TargetEstimatorState()

    def update(
        self, grid, objects: Mapping[str, Ellipsoid | None], camera: CameraInfo
    ) -> TargetEstimate:
        self.state, estimate = step(self.config, self.state, grid, objects, camera)
        return estimate
