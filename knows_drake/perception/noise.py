"""Perception-error models, for robustness tests and the benchmark's perception ablation.

Each model corrupts what the tracker reads, never the simulation: masks eroded or dilated by a
few pixels, camera frames dropped at random, Gaussian depth noise and pixels without depth, and a
label swap between two objects from a given time on.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from knows_drake.perception.frames import CameraFrame
from knows_drake.perception.masks import ObjectMasks


@dataclass
class PerceptionNoise:
    """YAML-loadable; all zero / empty: no corruption."""

    mask_erosion_px: int = 0
    mask_dilation_px: int = 0
    drop_probability: float = 0.0  # each camera frame is lost with this probability
    depth_noise_std: float = 0.0  # m, per pixel
    depth_dropout: float = 0.0  # fraction of pixels whose depth becomes NaN
    swap_labels: list[str] = field(default_factory=list)  # two labels exchanged ...
    swap_after: float = 0.0  # ... from this time on (s)

    def __post_init__(self):
        if self.mask_erosion_px < 0 or self.mask_dilation_px < 0:
            raise ValueError("mask erosion and dilation must be non-negative pixel counts")
        if not 0 <= self.drop_probability <= 1 or not 0 <= self.depth_dropout <= 1:
            raise ValueError("drop_probability and depth_dropout must lie in [0, 1]")
        if self.depth_noise_std < 0:
            raise ValueError("depth_noise_std must be non-negative")
        if self.swap_labels and len(self.swap_labels) != 2:
            raise ValueError(f"swap_labels names two labels, got {self.swap_labels}")

    @property
    def is_clean(self) -> bool:
        return self == PerceptionNoise()

    def apply(
        self,
        frames: list[CameraFrame],
        masks: dict[str, ObjectMasks],
        time: float,
        rng: np.random.Generator,
    ) -> tuple[list[CameraFrame], dict[str, ObjectMasks]]:
        """Corrupted copies of the frames and masks (dropped cameras are left out)."""
        if self.is_clean:
            return frames, masks
        out_frames, out_masks = [], {}
        for frame in frames:
            if rng.random() < self.drop_probability:
                continue
            depth = frame.depth
            if self.depth_noise_std > 0 or self.depth_dropout > 0:
                depth = depth + rng.normal(0.0, self.depth_noise_std, depth.shape).astype(
                    np.float32
                )
                depth[rng.random(depth.shape) < self.depth_dropout] = np.nan
                frame = replace(frame, depth=depth)
            out_frames.append(frame)
            if frame.name in masks:
                out_masks[frame.name] = self._corrupt_masks(masks[frame.name], time)
        return out_frames, out_masks

    def _corrupt_masks(self, masks: ObjectMasks, time: float) -> ObjectMasks:
        labels = list(masks.labels)
        image = masks.label_image
        if self.mask_erosion_px or self.mask_dilation_px:
            kernel_of = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)  # noqa: E731
            corrupted = {}
            for index, label in enumerate(labels):
                mask = (image == index).astype(np.uint8)
                if self.mask_erosion_px:
                    mask = cv2.erode(mask, kernel_of(self.mask_erosion_px))
                if self.mask_dilation_px:
                    mask = cv2.dilate(mask, kernel_of(self.mask_dilation_px))
                corrupted[label] = mask.astype(bool)
            masks = ObjectMasks.from_masks(corrupted, image.shape)
        if self.swap_labels and time >= self.swap_after:
            a, b = self.swap_labels
            if a in labels and b in labels:
                i, j = labels.index(a), labels.index(b)
                labels[i], labels[j] = labels[j], labels[i]
                masks = ObjectMasks(tuple(labels), masks.label_image)
        return masks
