"""Depth back-projection kernels: one pass over a camera's pixels serves every object.

The centroid of back-projected points is all the per-step update needs, so the kernel sums
world points per label instead of materialising clouds. Each label may carry a gate (an
ellipsoid around where its object can be now): pixels outside it are counted as rejected, not
summed, which keeps background pixels of a dilated mask, or a mask that now belongs to another
object, out of the centroid.
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _gated_label_sums(
    depth, label_image, K, R_WC, p_WC, near, far, gate_centres, gate_maps, gated, out
):
    """out[l] = [accepted count, sum x, sum y, sum z, rejected by gate, no depth]."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n_labels = out.shape[0]
    out[:] = 0.0
    height, width = depth.shape
    for v in range(height):
        for u in range(width):
            label = label_image[v, u]
            if label < 0 or label >= n_labels:
                continue
            z = depth[v, u]
            if not (z > near and z < far):  # NaN and inf fail too
                out[label, 5] += 1.0
                continue
            x_C = (u - cx) / fx * z
            y_C = (v - cy) / fy * z
            x = R_WC[0, 0] * x_C + R_WC[0, 1] * y_C + R_WC[0, 2] * z + p_WC[0]
            y = R_WC[1, 0] * x_C + R_WC[1, 1] * y_C + R_WC[1, 2] * z + p_WC[1]
            w = R_WC[2, 0] * x_C + R_WC[2, 1] * y_C + R_WC[2, 2] * z + p_WC[2]
            if gated[label]:
                dx = x - gate_centres[label, 0]
                dy = y - gate_centres[label, 1]
                dz = w - gate_centres[label, 2]
                M = gate_maps[label]
                a = M[0, 0] * dx + M[0, 1] * dy + M[0, 2] * dz
                b = M[1, 0] * dx + M[1, 1] * dy + M[1, 2] * dz
                c = M[2, 0] * dx + M[2, 1] * dy + M[2, 2] * dz
                if a * a + b * b + c * c > 1.0:
                    out[label, 4] += 1.0
                    continue
            out[label, 0] += 1.0
            out[label, 1] += x
            out[label, 2] += y
            out[label, 3] += w


def gated_label_sums(frame, label_image, n_labels, gate_centres=None, gate_maps=None, gated=None):
    """Per label: accepted pixel count, the sum of their world points, gate rejections and
    pixels without depth, as an (n_labels, 6) array.

    A gate for label l is the set {p : |gate_maps[l] (p - gate_centres[l])| <= 1}; labels with
    gated[l] False accept every pixel with a valid depth.
    """
    if label_image.shape != frame.depth.shape:
        raise ValueError(
            f"camera {frame.name!r}: mask shape {label_image.shape} differs from depth "
            f"{frame.depth.shape}"
        )
    if gated is None:
        gate_centres = np.zeros((n_labels, 3))
        gate_maps = np.zeros((n_labels, 3, 3))
        gated = np.zeros(n_labels, dtype=np.bool_)
    out = np.empty((n_labels, 6))
    _gated_label_sums(
        frame.depth,
        label_image,
        frame.K,
        frame.R_WC,
        frame.p_WC,
        float(frame.near),
        float(frame.far),
        np.ascontiguousarray(gate_centres, dtype=np.float64),
        np.ascontiguousarray(gate_maps, dtype=np.float64),
        np.ascontiguousarray(gated, dtype=np.bool_),
        out,
    )
    return out
