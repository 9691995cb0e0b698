"""Pinhole back-projection (OpenCV / Drake optical frame: +x right, +y down, +z forward)."""

import numpy as np


def back_project(K, R_WC, p_WC, u, v, z) -> np.ndarray:
    """World points p_W (N, 3) seen at pixels (u = column, v = row) with z-depth `z`."""
    u, v, z = (np.asarray(x, dtype=float).reshape(-1) for x in (u, v, z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p_C = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    return p_C @ np.asarray(R_WC).T + np.asarray(p_WC)
