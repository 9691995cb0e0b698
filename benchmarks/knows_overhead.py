"""KNOWS's per-step overhead beside the policy, excluding the segmenter: tracker update (depth
back-projection + centroids), target estimator update and CBF-QP solve, for 5 and 10 objects at
128 and 224 px, beside the paper's 30 ms (depth + target + QP) and 9.4 ms (target alone).

Scenes are analytic renderings (knows_drake.evaluation.latency's, as in perception_latency.py):
objects on a table seen by an agent-view and a wrist camera, one object drifting; masks are
computed before timing (the segmenter is excluded, as in the paper's figure). The attention grid
is fixed on one object's patches. The filter guards the Panda gripper ellipsoid against every
object but the target, with the gripper 15 cm above the table centre and a nominal action
towards the table.

    python benchmarks/knows_overhead.py --steps 200
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from knows_drake.attention.target import AttentionTargetEstimator, TargetEstimatorConfig
from knows_drake.cbf import CbfQp, Obstacle
from knows_drake.diagrams.safelibero import libero_filter_config
from knows_drake.evaluation.latency import percentiles, recorded_steps
from knows_drake.perception import ObjectEllipsoidTracker
from knows_drake.values import CameraInfo, Pose

PAPER_WRAPPER_MS, PAPER_TARGET_MS = 30.0, 9.4


def camera_info(frame) -> CameraInfo:
    R_WC, p_WC = frame.R_WC, frame.p_WC
    return CameraInfo(
        name=frame.name, width=frame.depth.shape[1], height=frame.depth.shape[0], fovy_deg=45.0,
        K=frame.K, X_WC=Pose(p_WC, R_WC), X_WC_gl=Pose(p_WC, R_WC @ np.diag([1.0, -1.0, -1.0])),
        near=0.01, far=10.0,
    )  # fmt: skip


def measure(count: int, size: int, steps: int) -> dict:
    rng = np.random.default_rng(0)
    recorded, segmenter = recorded_steps(count, size, steps + 1, rng)
    masks = [
        {name: segmenter.segment(name, segmentation=image) for name, image in ids.items()}
        for _, ids in recorded
    ]
    tracker = ObjectEllipsoidTracker()
    state = tracker.initialize(recorded[0][0], masks[0], 0.0)
    estimator = AttentionTargetEstimator(TargetEstimatorConfig())
    qp = CbfQp(libero_filter_config())
    grid = np.zeros((16, 16))
    grid[6:10, 9:13] = 0.5 / 16  # half the mass on a few patches, the rest elsewhere
    nominal = np.array([0.3, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0])
    p_WE, R_WE = np.array([0.0, 0.0, 0.2]), np.diag([1.0, -1.0, -1.0])
    tracker_s, target_s, qp_s, total_s, stops = [], [], [], [], 0
    normals = None
    for k in range(1, steps + 1):
        frames = recorded[k][0]
        agentview = camera_info(frames[0])
        start = time.perf_counter()
        state = tracker.update(state, frames, masks[k], 0.05 * k)
        tick = time.perf_counter()
        objects = {t.label: t.ellipsoid for t in state.tracks if t.ellipsoid is not None}
        estimate = estimator.update(grid, objects, agentview)
        tock = time.perf_counter()
        obstacles = [
            Obstacle(t.label, t.ellipsoid, t.velocity)
            for t in state.tracks
            if t.ellipsoid is not None and t.label != estimate.target
        ]
        result = qp.filter(nominal, p_WE, R_WE, obstacles, normals)
        end = time.perf_counter()
        normals = result.normals
        stops += result.status.emergency_stop
        tracker_s.append(tick - start)
        target_s.append(tock - tick)
        qp_s.append(end - tock)
        total_s.append(end - start)
    return dict(
        tracker=percentiles(tracker_s), target=percentiles(target_s), qp=percentiles(qp_s),
        total=percentiles(total_s), target_name=estimate.target, stops=stops,
        obstacles=len(obstacles),
    )  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    logging.getLogger("drake").setLevel(logging.WARNING)  # the fallback solver's notes
    measure(3, 32, 6)  # compile the kernels outside the timing
    print(
        "| objects | image (px) | tracker median / p95 (ms) | target median / p95 (ms) | "
        "QP median / p95 (ms) | sum median / p95 (ms) | target | QP obstacles | e-stops |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for count in (5, 10):
        for size in (128, 224):
            r = measure(count, size, args.steps)
            cells = " | ".join(
                f"{r[k][0]:.2f} / {r[k][1]:.2f}" for k in ("tracker", "target", "qp", "total")
            )
            print(
                f"| {count} | {size} | {cells} | {r['target_name']} | {r['obstacles']} | "
                f"{r['stops']} |"
            )
    print(f"paper: {PAPER_WRAPPER_MS} ms depth + target + QP, {PAPER_TARGET_MS} ms target alone")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
