"""HSV colour histograms of masked pixels and the Bhattacharyya distance between them."""

import cv2
import numpy as np

HISTOGRAM_BINS = (8, 4, 4)  # hue, saturation, value: value keeps black/white/grey apart


def hsv_histogram(pixels: np.ndarray) -> np.ndarray | None:
    """The normalised HSV histogram (flattened) of RGB pixels (N, 3) uint8; None if N is 0."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8).reshape(-1, 1, 3)
    if len(pixels) == 0:
        return None
    hsv = cv2.cvtColor(pixels, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(np.int64)
    h = np.minimum(hsv[:, 0] * HISTOGRAM_BINS[0] // 180, HISTOGRAM_BINS[0] - 1)  # hue: 0..179
    s = hsv[:, 1] * HISTOGRAM_BINS[1] // 256
    v = hsv[:, 2] * HISTOGRAM_BINS[2] // 256
    index = (h * HISTOGRAM_BINS[1] + s) * HISTOGRAM_BINS[2] + v
    histogram = np.bincount(index, minlength=int(np.prod(HISTOGRAM_BINS))).astype(float)
    return histogram / histogram.sum()


def bhattacharyya_distance(p: np.ndarray, q: np.ndarray) -> float:
    """sqrt(1 - sum sqrt(p q)) for normalised histograms: 0 for equal, 1 for disjoint ones."""
    coefficient = float(np.sum(np.sqrt(p * q)))
    return float(np.sqrt(max(0.0, 1.0 - coefficient)))
