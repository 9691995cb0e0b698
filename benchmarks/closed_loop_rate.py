"""The whole KNOWS control step in closed loop, against the 20 Hz control rate: the VLA's chunk
(amortised over the actions it executes), the attention extraction, the segmenter and the
tracker, the target estimator, the CBF-QP and the scene (physics and rendering), as they run in
an episode.

The step rate is the wall time between control steps (the real-time factor is the 50 ms period
over the mean step). Where it goes: each stage's innermost call is timed where the diagram's
systems make it (the VLA's infer, the extractor's grid, the segmenter, the tracker's update,
the estimator's step, the filter's QP, the scene's physics step and its renderer); these calls
do not nest, and "framework and the rest" is the step's time that none of them took (Drake's
ports and events, the collision monitor, image copies). One untimed episode first (the first
cell's first episode; `--warmup-episodes`) takes what a process pays once: numba's kernel
compilation, torch's graphs, the renderer's first frames.

    MUJOCO_GL=egl python benchmarks/closed_loop_rate.py --cells object:3:II --episodes 1
    MUJOCO_GL=egl python benchmarks/closed_loop_rate.py --device cuda --compile cudagraphs
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict

import numpy as np

from knows_drake.benchmark.scenarios import episode_scenarios
from knows_drake.benchmark.tasks import parse_cells
from knows_drake.evaluation import EvaluationOptions, episode_runner
from knows_drake.policies.compiled_calls import COMPILE_MODES
from knows_drake.systems import attention as attention_systems
from knows_drake.values import CONTROL_PERIOD

STAGES = (
    "VLA chunk",
    "attention extraction",
    "segmenter",
    "tracker",
    "target estimator",
    "CBF-QP filter",
    "physics step",
    "rendering",
)


class StageClock:
    """Seconds spent in each stage, accumulated by the wrappers `time` installs."""

    def __init__(self):
        self.seconds = defaultdict(float)

    def time(self, owner, attribute: str, stage: str) -> None:
        """Replaces `owner.attribute` (a callable) with a timed call of it."""
        call = getattr(owner, attribute)

        @functools.wraps(call)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return call(*args, **kwargs)
            finally:
                self.seconds[stage] += time.perf_counter() - start

        setattr(owner, attribute, timed)


def instrument(runner, clock: StageClock) -> None:
    """Times the stages of `runner`'s diagram (whichever of them it has)."""
    diagram, scene = runner.diagram, runner.scene

    def system(name):
        return diagram.GetSubsystemByName(name) if diagram.HasSubsystemNamed(name) else None

    policy = system("policy")
    if hasattr(policy, "policy"):  # a VlaPolicy
        clock.time(policy.policy, "infer", "VLA chunk")
    if (extractor := system("attention_extractor")) is not None:
        clock.time(extractor, "_read_grid", "attention extraction")
    if (tracker := system("ellipsoid_tracker")) is not None:
        clock.time(tracker._segmenter, "segment", "segmenter")
        clock.time(tracker._tracker, "step", "tracker")
    if system("target_estimator") is not None:
        clock.time(attention_systems, "step", "target estimator")
    if (cbf_filter := system("cbf_qp_filter")) is not None:
        clock.time(cbf_filter.qp, "filter", "CBF-QP filter")
    clock.time(scene, "step", "physics step")
    clock.time(scene._ensure_renderer(), "_render", "rendering")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="object:3:II")
    parser.add_argument("--episodes", type=int, default=1, help="per cell")
    parser.add_argument("--first-episode", type=int, default=30)
    parser.add_argument("--method", default="knows")
    parser.add_argument("--policy", default="house")
    parser.add_argument("--device", help="the VLA's device (default: the backend's)")
    parser.add_argument("--compile", choices=COMPILE_MODES, default="none", dest="compile_mode")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument(
        "--warmup-episodes", type=int, default=1,
        help="untimed episodes first (the first cell's first episode, repeated)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        cells = parse_cells(args.cells)
    except ValueError as error:
        parser.error(str(error))
    if args.warmup_episodes < 0:
        parser.error(f"--warmup-episodes must be at least 0, got {args.warmup_episodes}")
    clock, steps, instrumented = StageClock(), [], set()

    def run_episode(scenario, options, note=""):
        runner = episode_runner(args.method, scenario, options)
        if id(runner) not in instrumented:  # runners are reused within a process
            instrument(runner, clock)
            instrumented.add(id(runner))
        stamps = []
        stamp = lambda *_: stamps.append(time.perf_counter())  # noqa: E731
        result = runner.run(scenario, on_start=stamp, on_step=stamp)
        times = np.diff(stamps)
        print(
            f"{note}{scenario.key}: {len(times)} steps, mean {times.mean() * 1e3:.1f} ms, "
            f"success {result.success}, collision {result.collision}",
            flush=True,
        )
        return times

    for index, (suite, task, level) in enumerate(cells):
        options = EvaluationOptions(
            suite=suite, task=task, level=level, methods=(args.method,), policy=args.policy,
            device=args.device, compile_mode=args.compile_mode, image_size=args.image_size,
        )  # fmt: skip
        episodes = range(args.first_episode, args.first_episode + args.episodes)
        if index == 0 and args.warmup_episodes:
            first = episode_scenarios(suite, task, level, episodes[:1])[0]
            for _ in range(args.warmup_episodes):
                run_episode(first, options, note="warm-up, not timed: ")
            clock.seconds.clear()
        for scenario in episode_scenarios(suite, task, level, episodes):
            steps.append(run_episode(scenario, options))
    ms = np.concatenate(steps) * 1e3
    total_s = ms.sum() / 1e3
    print(
        f"\n{args.method}, policy {args.policy} ({args.device or 'default device'}, compile "
        f"{args.compile_mode}), {len(steps)} episodes, {len(ms)} control steps "
        f"after {args.warmup_episodes} untimed:\n"
    )
    print("| step median / mean / p95 (ms) | real-time factor at 20 Hz (period / mean step) |")
    print("|---|---|")
    mean = float(ms.mean())
    print(
        f"| {np.median(ms):.1f} / {mean:.1f} / {np.percentile(ms, 95):.1f} | "
        f"{CONTROL_PERIOD * 1e3 / mean:.2f} |"
    )
    print("\n| stage | ms per control step | share |")
    print("|---|---:|---:|")
    for stage in (*STAGES, "framework and the rest"):
        if stage == "framework and the rest":
            seconds = total_s - sum(clock.seconds.values())
        else:
            seconds = clock.seconds.get(stage, 0.0)
        print(f"| {stage} | {seconds * 1e3 / len(ms):.2f} | {seconds / total_s:.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
