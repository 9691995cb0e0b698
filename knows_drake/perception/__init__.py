"""Perception: per-object ellipsoids from segmentation masks and depth, tracked every step."""

from knows_drake.perception.end_effector import (
    carried_extent,
    end_effector_ellipsoid,
    end_effector_shape,
)
from knows_drake.perception.frames import CameraFrame
from knows_drake.perception.masks import ObjectMasks, Segmenter, SimulatorSegmenter
from knows_drake.perception.noise import PerceptionNoise
from knows_drake.perception.tracker import (
    ObjectEllipsoidTracker,
    TrackedObject,
    TrackerConfig,
    TrackerState,
    TrackStatus,
    obstacles_from_tracks,
)

__all__ = [
    "CameraFrame",
    "ObjectEllipsoidTracker",
    "ObjectMasks",
    "PerceptionNoise",
    "Segmenter",
    "SimulatorSegmenter",
    "TrackStatus",
    "TrackedObject",
    "TrackerConfig",
    "TrackerState",
    "carried_extent",
    "end_effector_ellipsoid",
    "end_effector_shape",
    "obstacles_from_tracks",
]
