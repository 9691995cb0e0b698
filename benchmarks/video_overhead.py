"""What writing an episode video adds to an episode's wall time: the same episode run with and
without EpisodeVisualization(video_dir=...), side by side, for a few policy x method settings.

The episode is deterministic (the expert; the house VLA reseeds its noise each episode), so both
runs take the same steps; they alternate (without, with, with, without, ...) so that a noisy
neighbour on the CPU hits both alike, and the table gives the median of the repeats. The video's
on_step is timed too, but it is not the video's own cost: reading the tick's values there
evaluates (and renders) what the diagram computes at that tick anyway, cached for its update.
Where the method renders no camera every step (the expert with no_cbf or naive; the house VLA
reads its cameras only at each chunk's inference), the video pays for the renders.

    python benchmarks/video_overhead.py --settings house:knows,expert:tracked_oracle --steps 120
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time


def run_pair(runner, scenario, video_dir, repeats: int):
    """[(wall without, wall with, CPU without, CPU with, steps, video s per frame)] for
    `repeats` alternating pairs (CPU: this process's, every thread's, the encoder's included)."""
    from knows_drake.visualization import EpisodeVisualization

    pairs = []
    for repeat in range(repeats):
        walls, cpus, video_s, steps = {}, {}, [], {}
        order = (False, True) if repeat % 2 == 0 else (True, False)
        for with_video in order:
            cpu_start = time.process_time()
            if with_video:
                viz = EpisodeVisualization(video_dir=video_dir).attach(runner)
                viz.begin(scenario)
                video_on_step = viz.on_step

                def on_step(step, scene, context, video_on_step=video_on_step, video_s=video_s):
                    start = time.perf_counter()
                    video_on_step(step, scene, context)
                    video_s.append(time.perf_counter() - start)

                result = runner.run(scenario, on_step=on_step)
                start = time.perf_counter()
                viz.finish(result)  # flushing the encoder belongs to the episode's cost
                finish_s = time.perf_counter() - start
                walls[True] = result.wall_s + finish_s
                if viz.errors:
                    raise RuntimeError(f"the video failed: {viz.errors}")
            else:
                result = runner.run(scenario)
                walls[False] = result.wall_s
            cpus[with_video] = time.process_time() - cpu_start
            if result.error:
                raise RuntimeError(f"the episode failed: {result.error}")
            steps[with_video] = result.steps
        if steps[True] != steps[False]:
            raise RuntimeError(f"the two runs took different steps: {steps}")
        pairs.append((walls[False], walls[True], cpus[False], cpus[True], steps[True],
                      statistics.median(video_s)))  # fmt: skip
    return pairs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--settings",
        default="house:knows,house:no_cbf,expert:tracked_oracle,expert:naive",
        help="comma-separated POLICY:METHOD pairs",
    )
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="I")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--steps", type=int, help="cut the episode to this many steps")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.evaluation import EvaluationOptions, episode_runner, scenarios_for

    rows = []
    with tempfile.TemporaryDirectory() as video_dir:
        for setting in args.settings.split(","):
            policy, method = setting.split(":")
            options = EvaluationOptions(
                suite=args.suite, task=args.task, level=args.level, policy=policy,
                methods=(method,), episodes=(args.episode,),
            )  # fmt: skip
            (scenario,) = scenarios_for(options)
            if args.steps:
                scenario = dataclasses.replace(scenario, max_steps=args.steps)
            runner = episode_runner(method, scenario, options)
            # Warm-up: compiled kernels, the renderer and the policy's first call.
            runner.run(dataclasses.replace(scenario, max_steps=3))
            pairs = run_pair(runner, scenario, video_dir, args.repeats)
            medians = [statistics.median(p[i] for p in pairs) for i in range(4)]
            rows.append((policy, method, pairs[0][4], *medians,
                         statistics.median(p[5] for p in pairs)))  # fmt: skip
            print(f"{setting}: {[tuple(round(x, 3) for x in p) for p in pairs]}", flush=True)
    print()
    print(f"{args.suite}/{args.task} level {args.level} episode {args.episode}, "
          f"median of {args.repeats} alternating pairs, {os.cpu_count()} CPUs")  # fmt: skip
    print("| policy | method | steps | wall without (s) | wall with video (s) | wall added | "
          "CPU without (s) | CPU with (s) | CPU added | video on_step ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for policy, method, steps, wall, wall_video, cpu, cpu_video, per_frame in rows:
        print(f"| {policy} | {method} | {steps} | {wall:.1f} | {wall_video:.1f} | "
              f"{100 * (wall_video - wall) / wall:+.0f} % | {cpu:.1f} | {cpu_video:.1f} | "
              f"{100 * (cpu_video - cpu) / cpu:+.0f} % | {1e3 * per_frame:.1f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
