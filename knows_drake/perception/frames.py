"""One camera's images at one step, as perception consumes them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knows_drake.geometry.camera import back_project


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """A camera's depth (and colour) with the intrinsics and pose they were taken with.

    Attributes:
        name: the camera's name (stable across steps: per-camera references are kept by it).
        depth: (H, W) metric z-depth along the optical axis; +inf, NaN or values outside
            [near, far] mark pixels without a measurement.
        K: 3x3 pinhole matrix (pixel centres at integer (u = column, v = row)).
        R_WC, p_WC: the optical frame's pose in W (OpenCV convention: +x right, +y down, +z
            forward).
        rgb: (H, W, 3) uint8 or None (colour is needed only for re-association).
        near, far: the valid depth range, metres.
    """

    name: str
    depth: np.ndarray
    K: np.ndarray
    R_WC: np.ndarray
    p_WC: np.ndarray
    rgb: np.ndarray | None = None
    near: float = 1e-3
    far: float = 1e3

    def __post_init__(self):
        depth = np.asarray(self.depth, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"camera {self.name!r}: depth must be (H, W), got {depth.shape}")
        K = np.asarray(self.K, dtype=float)
        R_WC = np.asarray(self.R_WC, dtype=float)
        p_WC = np.asarray(self.p_WC, dtype=float)
        if K.shape != (3, 3) or R_WC.shape != (3, 3) or p_WC.shape != (3,):
            raise ValueError(
                f"camera {self.name!r}: K and R_WC must be 3x3 and p_WC a 3-vector, got "
                f"{K.shape}, {R_WC.shape}, {p_WC.shape}"
            )
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R_WC)) and np.all(np.isfinite(p_WC))):
            raise ValueError(f"camera {self.name!r}: non-finite intrinsics or pose")
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != (*depth.shape, 3) or rgb.dtype != np.uint8:
                raise ValueError(
                    f"camera {self.name!r}: rgb must be uint8 {(*depth.shape, 3)}, got "
                    f"{rgb.dtype} {rgb.shape}"
                )
            object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R_WC", R_WC)
        object.__setattr__(self, "p_WC", p_WC)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    @classmethod
    def from_camera_info(cls, info, depth, rgb=None) -> CameraFrame:
        """From a knows_drake.sim.libero_scene.CameraInfo (or anything with name, K, X_WC
        (rotation, translation), near and far)."""
        return cls(
            name=info.name,
            depth=depth,
            K=info.K,
            R_WC=info.X_WC.rotation,
            p_WC=info.X_WC.translation,
            rgb=rgb,
            near=info.near,
            far=info.far,
        )

    def back_project(self, mask: np.ndarray) -> np.ndarray:
        """World points (N, 3) of the mask's pixels that have a valid depth."""
        v, u = np.nonzero(mask)
        z = self.depth[v, u].astype(float)
        valid = np.isfinite(z) & (z > self.near) & (z < self.far)
        return back_project(self.K, self.R_WC, self.p_WC, u[valid], v[valid], z[valid])
