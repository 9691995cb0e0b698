"""Per-step accuracy of the attention target estimator against the privileged target, and the
choice of its window K, area exponent beta and margin delta.

Runs KNOWS episodes (the policy's own attention names the target; the filter acts on it) and
logs, for every fresh attention frame, each tracked object's attention mass m_i and unoccluded
area alpha_i, the phase (reach until the target is lifted 3 cm, then place) and the privileged
focus (the target while reaching, the destination while placing). The estimator's decision
depends on (K, beta, delta) only through these per-frame records, so every configuration of a
grid is re-scored offline from one set of episodes. Each decision is one of:

- correct: the focus;
- task object: the other task object (target while placing, destination while reaching):
  still not an obstacle, so harmless to the filter;
- obstacle: an object that is neither, which the filter then ignores (the dangerous error);
- abstain: no target, every object is an obstacle (safe, but the real target blocks the grasp).

    python benchmarks/target_accuracy.py --cells spatial:0:I,object:1:III --episodes 5 \\
        --first-episode 30 --workers 2 --results results/target_frames.jsonl
    python benchmarks/target_accuracy.py --results results/target_frames.jsonl --table-only

With `--drive oracle` the estimator still runs on the policy's attention, but the filter also
spares the privileged target and destination (as `tracked_oracle` does), so that the policy's
grasps are not blocked by the estimator's own mistakes; with `--drive none` the filter spares
every object, so the episode is the policy's own (as No CBF) and the estimator only watches:
the way to reach the place phase with a policy that any filtering derails. Records keep their
`drive`; the table pools all records of the results file.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from knows_drake.attention.target import TargetEstimatorConfig
from knows_drake.benchmark.jobs import read_results
from knows_drake.benchmark.tasks import parse_cells
from knows_drake.evaluation.target_scoring import Setting, best_settings, table
from knows_drake.workers import run_jobs


def record_episode(job: dict) -> dict:
    """One KNOWS episode; its frames (JSON-ready)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from knows_drake.attention.head_selection import task_phase
    from knows_drake.benchmark.scenarios import episode_scenarios
    from knows_drake.evaluation import EvaluationOptions, episode_runner

    (scenario,) = episode_scenarios(job["suite"], job["task"], job["level"], (job["episode"],))
    options = EvaluationOptions(
        suite=job["suite"], task=job["task"], level=job["level"], methods=("knows",),
        policy=job["policy"], image_size=job["image_size"],
    )  # fmt: skip
    runner = episode_runner("knows", scenario, options)
    port = runner.diagram.GetOutputPort("target_estimate")
    frames, start, last = [], {}, [None]

    def on_step(step, scene, context):
        estimate = port.Eval(context)
        key = (estimate.frames, tuple(estimate.frame_mass.items()))
        if not estimate.frame_mass or key == last[0]:
            return  # no frame yet, or the frame of an earlier step
        last[0] = key
        height = scene.object_pose(scenario.target_object).translation[2]
        start.setdefault("height", height)
        phase = task_phase(height, start["height"])
        frames.append(
            {
                "step": step,
                "phase": phase,
                "target": estimate.target,
                "mass": dict(estimate.frame_mass),
                "area": dict(estimate.frame_area),
            }
        )

    started = time.perf_counter()
    spare = {"knows": None, "oracle": "task_objects", "none": "all"}[job.get("drive", "knows")]
    result = runner.run(scenario, on_step=on_step, spare=spare)
    return {
        **job,
        "key": scenario.key,
        "target_object": scenario.target_object,
        "destination": scenario.destination,
        "success": result.success,
        "collision": result.collision,
        "error": result.error,
        "frames": frames,
        "wall_s": time.perf_counter() - started,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="spatial:0:I,spatial:1:I,object:1:I,object:3:I")
    parser.add_argument("--episodes", type=int, default=5, help="per cell")
    parser.add_argument("--first-episode", type=int, default=30)
    parser.add_argument("--policy", default="house")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=Path("results/target_frames.jsonl"))
    parser.add_argument(
        "--drive",
        choices=("knows", "oracle", "none"),
        default="knows",
        help="knows: the filter spares only the estimated target; oracle: also the privileged "
        "target and destination; none: every object (the policy runs unfiltered)",
    )
    parser.add_argument("--table-only", action="store_true")
    args = parser.parse_args(argv)
    try:
        cells = parse_cells(args.cells)
    except ValueError as error:
        parser.error(str(error))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        done = {
            (record["key"], record.get("drive", "knows")) for record in read_results(args.results)
        }
        jobs = [
            {"suite": suite, "task": task, "level": level, "episode": episode,
             "policy": args.policy, "image_size": args.image_size, "drive": args.drive}
            for suite, task, level in cells
            for episode in range(args.first_episode, args.first_episode + args.episodes)
            if (f"{suite}/{task}/{level}/{episode}", args.drive) not in done
        ]  # fmt: skip

        def finished(record):
            with args.results.open("a") as out:
                out.write(json.dumps(record) + "\n")
            print(f"{record['key']}: {len(record['frames'])} frames, success {record['success']}")

        run_jobs(
            record_episode,
            jobs,
            workers=args.workers,
            on_result=lambda _job, record: finished(record),
        )
    episodes = [record for record in read_results(args.results) if not record["error"]]
    frames = sum(len(record["frames"]) for record in episodes)
    print(f"{len(episodes)} episodes, {frames} frames (errored episodes left out)\n")
    default = TargetEstimatorConfig()
    print("The estimator's defaults:")
    print(table(episodes, [Setting(default.window, default.beta, default.delta)]))
    print("\nBest of the grid (correct - 2 x obstacle):")
    print(table(episodes, best_settings(episodes)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
