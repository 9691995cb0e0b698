"""Per-frame latency of the attention target estimator (`AttentionTargetEstimator.update`) for
5 and 10 objects at 128 and 224 px (g = 16), beside the paper's 9.4 ms.

Scenes are objects on a table seen by the agent-view camera; every frame each object moves a
little (so nothing can be cached across frames) and the attention grid is a fresh random
softmax share concentrated on one object. Building the inputs is not timed; `update` is, whole
(validation, projection, the fused raster, masses, window and decision). Numba compilation is
excluded by warm-up frames.

    python benchmarks/target_latency.py               # a few seconds on 2 cores
    python benchmarks/target_latency.py --frames 2000
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from knows_drake.attention.target import (
    AttentionTargetEstimator,
    TargetEstimatorConfig,
    patch_coverage,
    project_ellipsoid,
    rasterise_silhouette,
)
from knows_drake.geometry import Ellipsoid
from knows_drake.perception.synthetic import look_at, pinhole
from knows_drake.values import CameraInfo, Pose

PAPER_MS = 9.4
GRID = 16


def agentview(size: int) -> CameraInfo:
    p_WC = np.array([1.0, 0.0, 0.8])
    R_WC = look_at(p_WC, [0.0, 0.0, 0.05])
    gl = Pose(p_WC, R_WC @ np.diag([1.0, -1.0, -1.0]))
    return CameraInfo("agentview", size, size, 45.0, pinhole(size), Pose(p_WC, R_WC), gl, 0.01, 10)


def scene(count: int, rng) -> dict[str, Ellipsoid]:
    objects = {}
    for i in range(count):
        angle = 2 * np.pi * i / count
        centre = np.array([0.25 * np.cos(angle), 0.25 * np.sin(angle), 0.05])
        objects[f"object_{i}"] = Ellipsoid(centre, np.eye(3), rng.uniform(0.02, 0.06, 3))
    return objects


def frames(count: int, size: int, steps: int, rng):
    """Per frame: (grid, objects). Objects jitter, object 0 sways and draws most attention."""
    camera = agentview(size)
    base = scene(count, rng)
    recorded = []
    for k in range(steps):
        objects = {
            name: e.moved_to(
                e.center + rng.normal(0.0, 0.002, 3) + [0.05 * np.sin(0.1 * k) * (i == 0), 0, 0]
            )
            for i, (name, e) in enumerate(base.items())
        }
        mask, _ = rasterise_silhouette(
            project_ellipsoid(objects["object_0"], camera), 0, size, size
        )
        grid = rng.dirichlet(np.full(GRID * GRID, 0.5)).reshape(GRID, GRID)
        grid = 0.3 * grid + 0.4 * patch_coverage(mask, GRID) / patch_coverage(mask, GRID).sum()
        recorded.append((grid, objects))
    return camera, recorded


def measure(count: int, size: int, steps: int, warmup: int) -> dict:
    rng = np.random.default_rng(0)
    camera, recorded = frames(count, size, steps + warmup, rng)
    estimator = AttentionTargetEstimator(TargetEstimatorConfig())
    samples = []
    for k, (grid, objects) in enumerate(recorded):
        start = time.perf_counter()
        estimate = estimator.update(grid, objects, camera)
        elapsed = time.perf_counter() - start
        if k >= warmup:
            samples.append(elapsed)
    ms = np.asarray(samples) * 1e3
    return dict(
        objects=count,
        size=size,
        median=float(np.median(ms)),
        p95=float(np.percentile(ms, 95)),
        target=estimate.target,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=500, help="timed frames per row")
    parser.add_argument("--warmup", type=int, default=20, help="untimed frames per row first")
    args = parser.parse_args(argv)
    measure(2, 32, 2, 1)  # compile the numba kernel (cached on disk after the first run)
    print("| objects | image (px) | update median (ms) | p95 (ms) | last target | paper (ms) |")
    print("|---|---|---|---|---|---|")
    for count in (5, 10):
        for size in (128, 224):
            row = measure(count, size, args.frames, args.warmup)
            print(
                f"| {count} | {size} | {row['median']:.3f} | {row['p95']:.3f} | "
                f"{row['target']} | {PAPER_MS} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
