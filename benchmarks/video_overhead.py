"""What writing an episode video adds to an episode: the same episode run with and without
EpisodeVisualization(video_dir=...), side by side, for a few policy x method settings.

The episode is deterministic (the expert; the house VLA reseeds its noise each episode), so both
runs take the same steps; they alternate (without, with, with, without, ...) so that a busy
neighbour on the CPU hits both alike, and the table gives the fastest of the repeats (the
least disturbed). Besides wall and process CPU time (every thread, the encoder's included) it
accounts for the video's own work, which neighbours cannot blur: the CPU time of its overlays
and encoding (EpisodeVideo.cpu_s) and the camera renders it adds (counted in the renderer),
as a share of the episode's CPU time without it. Reading the tick's values costs nothing of
its own: what the video evaluates at a tick the diagram computes at that tick anyway (cached for
its update). Where the method does not render both cameras every step (the expert with no_cbf
or naive; the house VLA reads its cameras only at each chunk's inference), the video pays for
the renders.

    python benchmarks/video_overhead.py --settings house:knows,expert:tracked_oracle --steps 60
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time


class RenderCounter:
    """Counts the scene's camera renders and their CPU time (a wrapper around LiberoScene's
    offscreen renderer, installed for the benchmark only)."""

    def __init__(self):
        from knows_drake.sim import libero_scene

        self.count, self.cpu_s = 0, 0.0
        renderer = libero_scene._OffscreenRenderer
        original = renderer._render

        def counted(renderer_self, *args, **kwargs):
            start = time.process_time()
            try:
                return original(renderer_self, *args, **kwargs)
            finally:
                self.count += 1
                self.cpu_s += time.process_time() - start

        renderer._render = counted

    def reset(self):
        self.count, self.cpu_s = 0, 0.0


def run_pairs(
    runner, scenario, video_dir, repeats: int, renders: RenderCounter, stride: int = 1
) -> list[dict]:
    """One dict per alternating pair: wall and CPU time, renders, the video's own CPU time."""
    from knows_drake.visualization import EpisodeVisualization

    pairs = []
    for repeat in range(repeats):
        pair = {}
        for with_video in (False, True) if repeat % 2 == 0 else (True, False):
            renders.reset()
            wall, cpu = time.perf_counter(), time.process_time()
            if with_video:
                viz = EpisodeVisualization(video_dir=video_dir, video_options={"stride": stride})
                result = viz.run(runner, scenario)  # finish() flushes the encoder: counted
                if viz.errors:
                    raise RuntimeError(f"the video failed: {viz.errors}")
                video = viz.last_video
                pair.update(
                    frames=video.frames, **{f"video_{k}": v for k, v in video.cpu_s.items()}
                )
            else:
                result = runner.run(scenario)
            key = "with" if with_video else "without"
            pair[f"wall_{key}"] = time.perf_counter() - wall
            pair[f"cpu_{key}"] = time.process_time() - cpu
            pair[f"renders_{key}"], pair[f"render_cpu_{key}"] = renders.count, renders.cpu_s
            if result.error:
                raise RuntimeError(f"the episode failed: {result.error}")
            pair[f"steps_{key}"] = result.steps
        if pair["steps_with"] != pair["steps_without"]:
            raise RuntimeError(f"the two runs took different steps: {pair}")
        pairs.append(pair)
    return pairs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--settings",
        default="house:knows,expert:tracked_oracle,house:no_cbf,expert:naive",
        help="comma-separated POLICY:METHOD pairs",
    )
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="I")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--steps", type=int, help="cut the episode to this many steps")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--stride", type=int, default=1, help="a video frame every STRIDE steps (EpisodeVideo)"
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.evaluation import EvaluationOptions, episode_runner, scenarios_for

    renders = RenderCounter()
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
            # Warm-up: compiled kernels, the renderer, the policy's first call, the encoder.
            from knows_drake.visualization import EpisodeVisualization

            EpisodeVisualization(video_dir=video_dir).run(
                runner, dataclasses.replace(scenario, max_steps=3)
            )
            pairs = run_pairs(runner, scenario, video_dir, args.repeats, renders, args.stride)
            for pair in pairs:
                print(setting, {k: round(v, 3) for k, v in pair.items()}, flush=True)
            rows.append((policy, method, pairs))
    print()
    print(f"{args.suite}/{args.task} level {args.level} episode {args.episode}, {args.repeats} "
          f"alternating pairs (fastest of each), a frame every {args.stride} step(s), "
          f"{os.cpu_count()} CPUs")  # fmt: skip
    print("| policy | method | steps | wall without (s) | wall with video (s) | wall added | "
          "CPU without (s) | CPU with (s) | CPU added | overlays + encoding ms / frame | "
          "renders added | video's own work / CPU without |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for policy, method, pairs in rows:
        wall = min(p["wall_without"] for p in pairs)
        wall_video = min(p["wall_with"] for p in pairs)
        cpu = min(p["cpu_without"] for p in pairs)
        cpu_video = min(p["cpu_with"] for p in pairs)
        frames = pairs[0]["frames"]
        own = min(p["video_drawing"] + p["video_encoding"] for p in pairs)
        added = pairs[0]["renders_with"] - pairs[0]["renders_without"]
        render_s = sum(p["render_cpu_with"] + p["render_cpu_without"] for p in pairs) / max(
            sum(p["renders_with"] + p["renders_without"] for p in pairs), 1
        )
        accounted = (own + added * render_s) / cpu
        print(f"| {policy} | {method} | {pairs[0]['steps_with']} | {wall:.1f} | {wall_video:.1f} "
              f"| {100 * (wall_video - wall) / wall:+.0f} % | {cpu:.1f} | {cpu_video:.1f} | "
              f"{100 * (cpu_video - cpu) / cpu:+.0f} % | {1e3 * own / frames:.1f} | {added} | "
              f"{100 * accounted:.0f} % |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
