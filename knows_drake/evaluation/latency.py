"""Inputs and statistics shared by the latency benchmarks (benchmarks/*_latency.py,
*_overhead.py): analytic tabletop scenes recorded step by step, a seeded random policy
observation, and the median and 95th percentile of timed samples."""

from __future__ import annotations

import numpy as np

from knows_drake.geometry import Ellipsoid
from knows_drake.perception import SimulatorSegmenter
from knows_drake.perception.synthetic import look_at, pinhole, render
from knows_drake.policies.interface import Observation

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def random_observation(size: int, instruction: str = INSTRUCTION) -> Observation:
    """Seeded noise images and a zero state (latency does not depend on the content)."""
    rng = np.random.default_rng(0)
    return Observation(
        rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        np.zeros(8),
        instruction,
    )


def scene_objects(count: int, rng) -> list:
    """(name, ellipsoid, colour) of `count` objects on a 0.25 m circle round the table centre."""
    objects = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        centre = np.array([0.25 * np.cos(angle), 0.25 * np.sin(angle), 0.05])
        axes = rng.uniform(0.02, 0.06, 3)
        objects.append((f"object_{i}", Ellipsoid(centre, np.eye(3), axes), (40 + 20 * i, 90, 160)))
    return objects


def recorded_steps(count: int, size: int, steps: int, rng):
    """Per step: frames and the simulator-style instance images (id i + 1 for object i)."""
    base = scene_objects(count, rng)
    recorded = []
    for k in range(steps):
        drift = np.array([0.002 * k, 0.0, 0.0])  # one object moves, like a Level III obstacle
        objects = [(n, e.translated(drift) if i == 0 else e, c) for i, (n, e, c) in enumerate(base)]
        wrist = np.array([0.3 - 0.001 * k, 0.0, 0.55])
        frames, ids = [], {}
        for name, p_WC, target in (
            ("agentview", np.array([1.0, 0.0, 0.8]), [0.0, 0.0, 0.05]),
            ("wrist", wrist, [0.1, 0.0, 0.0]),
        ):
            frame, masks = render(name, pinhole(size), look_at(p_WC, target), p_WC, size, objects)
            frames.append(frame)
            ids[name] = masks.label_image + 1  # instance ids: 0 is the table
        recorded.append((frames, ids))
    names = ("table", *(n for n, *_ in base))
    return recorded, SimulatorSegmenter(names, names[1:])


def percentiles(samples_s) -> tuple[float, float]:
    """Median and 95th percentile, in ms, of samples in s."""
    ms = np.asarray(samples_s) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 95))
