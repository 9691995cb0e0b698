"""Object masks and the Segmenter interface.

A segmenter names the movable objects it sees in one camera image. Its result, `ObjectMasks`, is
a label image (one label index per pixel, -1 for none) plus the label names: one pass over the
pixels then serves every object, which keeps the per-step centroid update cheap. A segmenter
whose masks overlap (a learned one) resolves each pixel to one label when it builds the image
(`ObjectMasks.from_masks`: later masks win).

Labels are stable names (e.g. BDDL object names). A learned segmenter may swap them between
objects from one step to the next; the tracker re-associates by colour (tracker.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, eq=False)
class ObjectMasks:
    """label_image (H, W) int32: index into `labels`, -1 where no object is."""

    labels: tuple[str, ...]
    label_image: np.ndarray

    def __post_init__(self):
        labels = tuple(str(label) for label in self.labels)
        if len(set(labels)) != len(labels):
            raise ValueError(f"duplicate mask labels: {labels}")
        image = np.asarray(self.label_image)
        if image.ndim != 2 or not np.issubdtype(image.dtype, np.integer):
            raise ValueError(
                f"label_image must be a 2-D integer image, got {image.dtype} {image.shape}"
            )
        image = image.astype(np.int32, copy=False)
        if image.size and (image.min() < -1 or image.max() >= len(labels)):
            raise ValueError(
                f"label_image values must lie in [-1, {len(labels) - 1}], "
                f"got [{image.min()}, {image.max()}]"
            )
        image.flags.writeable = False
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "label_image", image)

    @classmethod
    def from_masks(cls, masks: Mapping[str, np.ndarray], shape: tuple[int, int]) -> ObjectMasks:
        """From boolean masks by label; where masks overlap, the later one wins."""
        image = np.full(shape, -1, dtype=np.int32)
        for index, mask in enumerate(masks.values()):
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != tuple(shape):
                raise ValueError(f"mask shape {mask.shape} differs from the image's {shape}")
            image[mask] = index
        return cls(tuple(masks), image)

    def mask(self, label: str) -> np.ndarray:
        """(H, W) bool; all False for a label this segmentation does not have."""
        if label not in self.labels:
            return np.zeros(self.label_image.shape, dtype=bool)
        return self.label_image == self.labels.index(label)

    def pixel_counts(self) -> dict[str, int]:
        counts = np.bincount(self.label_image.ravel() + 1, minlength=len(self.labels) + 1)
        return {label: int(count) for label, count in zip(self.labels, counts[1:], strict=True)}


@runtime_checkable
class Segmenter(Protocol):
    """Masks of the movable objects in one camera image.

    `inputs` names the images the segmenter needs, from {"rgb", "depth", "segmentation"}
    ("segmentation": the simulator's instance-id image). The caller passes those as keywords;
    a segmenter whose `uses_camera_info` is true also gets `camera_info` (the camera's
    CameraInfo at that step). `name`, where it has one, is what result rows record.
    """

    inputs: frozenset[str]

    def segment(self, camera: str, **images: np.ndarray) -> ObjectMasks: ...


class SimulatorSegmenter:
    """Reads the simulator's instance segmentation (what the paper's Naive baseline calls
    ground-truth segmentation): the mask of each named object, labelled by its name.

    Args:
        instance_names: the segmentation's label table (`instance_names[id]` names id).
        object_names: the objects to segment (e.g. the scene's movable objects).
    """

    inputs = frozenset({"segmentation"})
    name = "simulator"  # what result rows record as their segmenter

    def __init__(self, instance_names: Sequence[str], object_names: Sequence[str]):
        instance_names = tuple(instance_names)
        missing = [name for name in object_names if name not in instance_names]
        if missing:
            raise ValueError(f"objects {missing} are not segmentation instances {instance_names}")
        self._labels = tuple(object_names)
        # instance id -> label index; index 0 of the table serves id -1 (nothing seen).
        self._lookup = np.full(len(instance_names) + 1, -1, dtype=np.int32)
        for index, name in enumerate(self._labels):
            self._lookup[instance_names.index(name) + 1] = index

    @property
    def labels(self) -> tuple[str, ...]:
        return self._labels

    def segment(self, camera: str, *, segmentation: np.ndarray, **_) -> ObjectMasks:
        ids = np.asarray(segmentation)
        if ids.ndim != 2:
            raise ValueError(f"camera {camera!r}: segmentation must be (H, W), got {ids.shape}")
        known = (ids >= 0) & (ids < len(self._lookup) - 1)  # unknown ids: no object
        return ObjectMasks(self._labels, self._lookup[np.where(known, ids + 1, 0)])
