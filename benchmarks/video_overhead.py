"""What writing an episode video adds to an episode: the same episode run with and without
EpisodeVisualization(video_dir=...), side by side, for a few policy x method settings and video
settings, after what one camera render costs by image size.

Renders: one camera's colour image (LiberoScene.rgb: render, read back, depth conversion), in
process CPU time, at each image size, with and without frustum culling (the scene's default),
one render per step and camera over a few steps.

Episodes: each setting runs without a video and with each video mode, alternating (the order
reversed every other repeat) so that a busy neighbour on the CPU hits all alike; the table gives
the fastest of the repeats (the least disturbed). The episode is deterministic (the expert; the
house VLA reseeds its noise each episode), so every run takes the same steps. Video modes:

    before   the previous defaults: a frame every step, renders without frustum culling (and
             the run without a video also without it)
    every    a frame every step (`video_options={"stride": 1}`), culled renders
    default  the defaults: frames chosen to fit the budget (EpisodeVideo's `budget`)

Besides wall and process CPU time (every thread) it accounts for the video's own work, which
neighbours blur much less: the CPU time of the renders it asked for, its overlays and encoding
(EpisodeVideo.cpu_s), as a share of the episode's CPU time without it (the fastest run) and of
the rest of the run it was recorded in (median of the repeats; what EpisodeVideo's budget
holds). Reading the tick's values
costs nothing of its own: what the video evaluates at a tick the diagram computes at that tick
anyway (cached for its update), renders included; renders added counts the scene's renders
with the video minus without (RenderCounter).

    python benchmarks/video_overhead.py --settings house:knows,expert:tracked_oracle --steps 80
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

MODES = ("before", "every", "default")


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


def render_costs(scenario, sizes, steps: int) -> list[tuple]:
    """(size, camera, culled, ms per render) rows: each step renders every camera once, with
    culling on even steps and off on odd ones."""
    import numpy as np

    from knows_drake.benchmark.scenarios import make_scene, reset_scene

    rows = []
    for size in sizes:
        scene = make_scene(scenario, image_size=size)
        try:
            reset_scene(scene, scenario)
            scene.rgb(scene.camera_names[0])  # the renderer's start-up
            spent = {}
            hold = np.array([0, 0, 0, 0, 0, 0, -1.0])
            for k in range(2 * steps):
                scene.step(hold)
                culled = k % 2 == 0
                scene.frustum_culling = culled
                for camera in scene.camera_names:
                    start = time.process_time()
                    scene.rgb(camera)
                    spent.setdefault((camera, culled), []).append(time.process_time() - start)
            for (camera, culled), times in sorted(spent.items()):
                rows.append((size, camera, culled, 1e3 * float(np.median(times))))
        finally:
            scene.close()
    return rows


def run_one(runner, scenario, video_dir, mode: str | None, budget: float | None) -> dict:
    """One run: mode None runs without a video (culling off for "before"'s baseline: mode
    "before-without")."""
    from knows_drake.visualization import EpisodeVisualization

    runner.scene.frustum_culling = mode not in ("before", "before-without")
    run = {}
    wall, cpu = time.perf_counter(), time.process_time()
    if mode in MODES:
        options = {} if mode == "default" else {"stride": 1}
        if mode == "default" and budget is not None:
            options["budget"] = budget
        viz = EpisodeVisualization(video_dir=video_dir, video_options=options)
        result = viz.run(runner, scenario)  # finish() flushes the encoder: counted
        if viz.errors:
            raise RuntimeError(f"the video failed: {viz.errors}")
        video = viz.last_video
        run.update(frames=video.frames, video_renders=video.renders)
        run.update({f"video_{k}": v for k, v in video.cpu_s.items()})
    else:
        result = runner.run(scenario)
    run["wall"] = time.perf_counter() - wall
    run["cpu"] = time.process_time() - cpu
    if result.error:
        raise RuntimeError(f"the episode failed: {result.error}")
    run["steps"] = result.steps
    return run


def run_repeats(runner, scenario, video_dir, modes, repeats, renders, budget) -> list[dict]:
    """One dict per repeat: mode -> its run (with "renders" counted), "without" and
    "before-without" the runs without a video."""
    others = [mode for mode in modes if mode != "before"]
    order = ["without", *others]
    if "before" in modes:  # its own baseline, without culling, beside it
        order = ["before-without", "before", *order]
    results = []
    for repeat in range(repeats):
        runs = {}
        for mode in order if repeat % 2 == 0 else order[::-1]:
            renders.reset()
            runs[mode] = run_one(runner, scenario, video_dir, mode, budget)
            runs[mode]["renders"] = renders.count
        steps = {run["steps"] for run in runs.values()}
        if len(steps) != 1:
            raise RuntimeError(f"the runs took different steps: {runs}")
        results.append(runs)
    runner.scene.frustum_culling = True
    return results


def summary(repeats: list[dict], mode: str) -> dict:
    base = "before-without" if mode == "before" else "without"
    wall0 = min(r[base]["wall"] for r in repeats)
    cpu0 = min(r[base]["cpu"] for r in repeats)
    wall = min(r[mode]["wall"] for r in repeats)
    cpu = min(r[mode]["cpu"] for r in repeats)
    first = repeats[0][mode]
    own = min(r[mode]["video_rendering"] + r[mode]["video_drawing"] + r[mode]["video_encoding"]
              for r in repeats)  # fmt: skip
    overlays = min(r[mode]["video_drawing"] + r[mode]["video_encoding"] for r in repeats)
    # The video's own share of the run it was recorded in (what its budget holds), median.
    shares = sorted(
        own_s / (r[mode]["cpu"] - own_s)
        for r in repeats
        for own_s in [sum(r[mode][f"video_{k}"] for k in ("rendering", "drawing", "encoding"))]
    )
    return dict(
        share=shares[len(shares) // 2],
        steps=first["steps"], frames=first["frames"], wall0=wall0, wall=wall, cpu0=cpu0,
        cpu=cpu, own=own, per_frame_ms=1e3 * overlays / first["frames"],
        added=first["renders"] - repeats[0][base]["renders"], video_renders=first["video_renders"],
    )  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--settings",
        default="house:knows,expert:tracked_oracle,house:no_cbf,expert:naive",
        help="comma-separated POLICY:METHOD pairs",
    )
    parser.add_argument("--modes", default=",".join(MODES), help=f"video modes among {MODES}")
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--level", default="I")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--steps", type=int, help="cut the episode to this many steps")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--budget", type=float, help="EpisodeVideo's budget in mode default")
    parser.add_argument("--render-sizes", default="128,160,256",
                        help="image sizes of the render table ('' for none)")  # fmt: skip
    parser.add_argument("--render-steps", type=int, default=8)
    args = parser.parse_args(argv)
    modes = tuple(args.modes.split(","))
    if not set(modes) <= set(MODES):
        parser.error(f"--modes: choose among {MODES}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.evaluation import EvaluationOptions, episode_runner, scenarios_for
    from knows_drake.visualization import EpisodeVisualization

    render_rows = []
    if args.render_sizes:
        options = EvaluationOptions(suite=args.suite, task=args.task, level=args.level,
                                    policy="expert", episodes=(args.episode,))  # fmt: skip
        (scenario,) = scenarios_for(options)[:1]
        sizes = [int(size) for size in args.render_sizes.split(",")]
        render_rows = render_costs(scenario, sizes, args.render_steps)
        for row in render_rows:
            print("render", row, flush=True)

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
            EpisodeVisualization(video_dir=video_dir).run(
                runner, dataclasses.replace(scenario, max_steps=3)
            )
            repeats = run_repeats(
                runner, scenario, video_dir, modes, args.repeats, renders, args.budget
            )
            for runs in repeats:
                for mode, run in runs.items():
                    print(setting, mode, {k: round(v, 3) for k, v in run.items()}, flush=True)
            rows.append((policy, method, repeats))

    print()
    if render_rows:
        print(f"One camera render (LiberoScene.rgb), process CPU ms, median of "
              f"{args.render_steps} steps, {os.cpu_count()} CPUs")  # fmt: skip
        print("| image size | camera | culled | ms |")
        print("|---:|---|---|---:|")
        for size, camera, culled, ms in render_rows:
            print(f"| {size} | {camera} | {'yes' if culled else 'no'} | {ms:.1f} |")
        print()
    print(f"{args.suite}/{args.task} level {args.level} episode {args.episode}, {args.repeats} "
          f"alternating repeats (fastest of each), {os.cpu_count()} CPUs")  # fmt: skip
    print(
        "| policy | method | video | steps | frames | wall without (s) | with video (s) | "
        "wall added | CPU without (s) | with (s) | CPU added | overlays + encoding, "
        "ms / frame | renders added | own work / CPU without | own work / rest of its run |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for policy, method, repeats in rows:
        for mode in modes:
            s = summary(repeats, mode)
            print(f"| {policy} | {method} | {mode} | {s['steps']} | {s['frames']} | "
                  f"{s['wall0']:.1f} | {s['wall']:.1f} | "
                  f"{100 * (s['wall'] - s['wall0']) / s['wall0']:+.0f} % | {s['cpu0']:.1f} | "
                  f"{s['cpu']:.1f} | {100 * (s['cpu'] - s['cpu0']) / s['cpu0']:+.0f} % | "
                  f"{s['per_frame_ms']:.1f} | {s['added']} | "
                  f"{100 * s['own'] / s['cpu0']:.0f} % | {100 * s['share']:.0f} % |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
