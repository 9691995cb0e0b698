"""Per-step perception latency: depth back-projection + centroid update, and the whole
tracker update, for 5 and 10 objects at 128 and 224 px (two cameras), beside the paper's
9.1 ms for depth + centroid (RTX PRO 6000 host).

Scenes are analytic renderings (knows_drake.perception.synthetic): objects on a table seen by
two cameras, one of them moving every step, so that mask sizes and gates change as in an
episode. Rendering is not timed; segmentation is (the simulator segmenter's label lookup).

    python benchmarks/perception_latency.py            # about a minute on 2 cores
    python benchmarks/perception_latency.py --steps 500
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from knows_drake.evaluation.latency import percentiles, recorded_steps
from knows_drake.perception import ObjectEllipsoidTracker
from knows_drake.perception.depth import gated_label_sums

PAPER_DEPTH_CENTROID_MS = 9.1


def measure(count: int, size: int, steps: int) -> dict:
    rng = np.random.default_rng(0)
    recorded, segmenter = recorded_steps(count, size, steps + 1, rng)
    tracker = ObjectEllipsoidTracker()

    def masks_of(ids):
        return {name: segmenter.segment(name, segmentation=image) for name, image in ids.items()}

    frames, ids = recorded[0]
    state = tracker.initialize(frames, masks_of(ids), 0.0)
    centroid_s, update_s = [], []
    for k, (frames, ids) in enumerate(recorded[1:], start=1):
        masks = masks_of(ids)
        start = time.perf_counter()
        for frame in frames:  # the kernel alone: back-projection and per-label sums
            gated_label_sums(frame, masks[frame.name].label_image, count)
        centroid_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        masks = masks_of(ids)  # segmentation lookup included in the whole update
        state = tracker.update(state, frames, masks, 0.05 * k)
        update_s.append(time.perf_counter() - start)
    tracked = sum(t.visible for t in state.tracks)
    return dict(
        objects=count,
        size=size,
        centroid=percentiles(centroid_s),
        update=percentiles(update_s),
        tracked=tracked,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    gated_label_sums  # noqa: B018 - compiled on first use; warm it up with a tiny scene
    measure(2, 32, 3)
    print(
        "| objects | image (px) | depth + centroid median / p95 (ms) | whole tracker update "
        "median / p95 (ms) | tracked at the end | paper depth + centroid (ms) |"
    )
    print("|---|---|---|---|---|---|")
    for count in (5, 10):
        for size in (128, 224):
            row = measure(count, size, args.steps)
            print(
                f"| {count} | {size} | {row['centroid'][0]:.3f} / {row['centroid'][1]:.3f} | "
                f"{row['update'][0]:.3f} / {row['update'][1]:.3f} | {row['tracked']}/{count} | "
                f"{PAPER_DEPTH_CENTROID_MS} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
