"""The main entry point: run SafeLIBERO episodes with a policy and a safety method.

    python -m knows_drake.run --level II
    python -m knows_drake.run --suite spatial --task 0 --level II --method naive --episodes 5 \\
        --policy expert
    python -m knows_drake.run --level III --policy runs/house_vla/policy  # a checkpoint folder
    python -m knows_drake.run --level III --method knows --policy lerobot/pi05_libero_finetuned \\
        --attention-unit 9,0                                     # pi0.5 (weights in the cache)
    python -m knows_drake.run --safelibero-root /path/to/SafeLIBERO/libero/libero --level I
    python -m knows_drake.run --policy expert --method tracked_oracle --episodes 1 --meshcat \\
        --meshcat-html out/episode.html --video out    # watch it: Meshcat, its recording, MP4

Policies: `house` (default) is the house VLA checkpoint shipped in the package, run in receding
horizon (`--actions-per-chunk` of each chunk, default 4 of 8); a folder holding a house-VLA
checkpoint works the same way; a lerobot pi0.5 checkpoint (a folder or a hub id such as
lerobot/pi05_libero_finetuned) runs 5 of each 50-action chunk by default, at 224 px; a
ws://host:port policy server (python -m knows_drake.policies.server) runs remotely; `expert` is
the privileged scripted expert; `idle` holds still. KNOWS reads the house VLA's selected
attention unit from its checkpoint; for pi0.5 give it with --attention-unit LAYER,HEAD.

Each finished episode is appended as one JSON line to the results file (default
results/<suite>_<task>_<level>.jsonl); a re-run skips the episodes already there. A summary table
of SR / CR / SSR per method ends the run. `--workers N` runs episodes in N processes;
`--backend ray --ray-address auto` runs each as a task on a Ray cluster (README, "Ray").
"""

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from knows_drake.benchmark.methods import METHODS
from knows_drake.benchmark.metrics import format_summary, summarize
from knows_drake.benchmark.tables import contact_parts_table
from knows_drake.benchmark.tasks import LEVELS, SUITES
from knows_drake.cbf import solver_names
from knows_drake.evaluation import (
    POLICIES,
    EvaluationOptions,
    add_backend_arguments,
    add_filter_setting_arguments,
    episode_list,
    missing_attention_unit,
    run,
    run_watched,
)
from knows_drake.policies.loading import VLA_DEFAULTS, vla_kind
from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS, PI05_COMPILE_MODES
from knows_drake.visualization import EpisodeVisualization


def parse_args(argv=None) -> EvaluationOptions:
    parser = argparse.ArgumentParser(prog="python -m knows_drake.run", description=__doc__)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--suite", default="spatial", help=f"one of {', '.join(SUITES)}")
    parser.add_argument("--task", type=int, default=0, help="task index in the suite, 0-3")
    parser.add_argument("--level", default="II", help="safety level: I, II or III")
    parser.add_argument(
        "--method", default="no_cbf,naive", help=f"comma-separated, from {', '.join(METHODS)}"
    )
    parser.add_argument(
        "--episodes",
        type=episode_list,
        default=tuple(range(5)),
        help="a count (5), a range (10-19) or a list (3,7,9); 50 per task",
    )
    parser.add_argument(
        "--policy",
        default="house",
        help=f"one of {', '.join(POLICIES)}, a house-VLA or pi0.5 checkpoint folder, a hub id "
        "(lerobot/pi05_libero_finetuned) or a ws:// policy server",
    )
    parser.add_argument(
        "--actions-per-chunk",
        type=int,
        help="VLA policies: actions executed from each chunk before the next inference "
        f"(default: {VLA_DEFAULTS['house'][0]} for the house VLA, {VLA_DEFAULTS['pi05'][0]} "
        "for pi0.5)",
    )
    parser.add_argument(
        "--attention-unit",
        help="LAYER,HEAD of the attention KNOWS reads (default: the house VLA's selected unit; "
        "required for pi0.5)",
    )
    parser.add_argument("--device", help="the VLA's device (default: cuda for pi0.5 if present)")
    parser.add_argument(
        "--attention-kernels", choices=PI05_ATTENTION_KERNELS, default="sdpa",
        help="pi0.5: fused SDPA attention or lerobot's eager attention (same actions within "
        "bf16 rounding; extraction works under both)",
    )  # fmt: skip
    parser.add_argument(
        "--compile", choices=PI05_COMPILE_MODES, default="none", dest="compile_mode",
        help="house VLA and pi0.5: run each chunk compiled (torch.compile modes) or as one "
        "CUDA graph (cudagraphs, CUDA only), warmed up once when the policy loads; none: the "
        "eager path. Extraction works under all",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=1,
        help="parallel episodes (processes, or Ray tasks in flight; 0 with --ray-address: one "
        "per CPU of the cluster)",
    )  # fmt: skip
    add_backend_arguments(parser)
    parser.add_argument("--results", type=Path, help="JSON-lines results file")
    parser.add_argument(
        "--safelibero-root",
        type=Path,
        help="run an original SafeLIBERO tree (bddl_files, init_files, assets)",
    )
    parser.add_argument("--solver", default="osqp", help="QP solver for filtered methods")
    parser.add_argument(
        "--image-size", type=int, help="rendered camera size (default: 128 house, 224 pi0.5)"
    )
    add_filter_setting_arguments(parser)
    add_watch_arguments(parser)
    args = parser.parse_args(argv)

    def fail(message):
        parser.error(message)  # one line, exit status 2

    if watching(args) and (args.workers != 1 or args.backend != "process"):
        fail("--meshcat, --meshcat-html and --video watch episodes in this process: --workers 1")

    if args.suite not in SUITES:
        fail(f"unknown suite {args.suite!r}; choose one of {', '.join(SUITES)}")
    if not 0 <= args.task < 4:
        fail(f"task index {args.task} out of range; each suite has tasks 0-3")
    if args.level not in LEVELS:
        fail(f"unknown level {args.level!r}; choose one of {', '.join(LEVELS)}")
    methods = tuple(m.strip() for m in args.method.split(",") if m.strip())
    for method in methods:
        if method not in METHODS:
            fail(f"unknown method {method!r}; choose from {', '.join(METHODS)}")

    kind = None if args.policy in ("expert", "idle") else vla_kind(args.policy)
    if args.policy not in POLICIES and kind is None:
        fail(
            f"unknown policy {args.policy!r}; choose one of {', '.join(POLICIES)}, or give a "
            "house-VLA or pi0.5 checkpoint folder, a hub id or a ws:// policy server"
        )
    reads_attention = any(METHODS[m].reads_attention for m in methods)
    if reads_attention and kind is None:
        fail(f"method knows reads the policy's attention: --policy {args.policy} has none")
    attention_unit = None
    if args.attention_unit is not None:
        try:
            layer, head = (int(x) for x in args.attention_unit.split(","))
        except ValueError:
            fail(f"--attention-unit {args.attention_unit!r}: give LAYER,HEAD, e.g. 9,0")
        if layer < 0 or head < 0:
            fail("--attention-unit: layer and head must be >= 0")
        attention_unit = (layer, head)
    if args.attention_kernels != "sdpa" and kind != "pi05":
        fail(f"--attention-kernels applies to pi0.5 only, not --policy {args.policy}")
    if args.compile_mode != "none" and kind not in ("house", "pi05"):
        fail(
            f"--compile applies to a VLA in this process only, not --policy {args.policy} (a "
            "policy server takes its own --compile)"
        )
    if reads_attention and kind == "pi05" and attention_unit is None:
        fail("method knows with pi0.5 needs --attention-unit LAYER,HEAD")
    if attention_unit is None and (problem := missing_attention_unit(args.policy, methods)):
        fail(problem + ", or give --attention-unit LAYER,HEAD")
    default_actions, default_size = VLA_DEFAULTS.get(kind, VLA_DEFAULTS["house"])
    actions_per_chunk = args.actions_per_chunk or default_actions
    if args.actions_per_chunk is not None and args.actions_per_chunk < 1:
        fail("--actions-per-chunk must be at least 1")
    if not all(0 <= e < 50 for e in args.episodes) or not args.episodes:
        fail("episodes must lie in 0-49 (50 per task and level)")
    if args.workers < (0 if args.ray_address else 1):
        fail("--workers must be at least 1 (0 only with --ray-address)")
    if args.backend != "ray" and (args.ray_address or args.ray_gpus):
        fail("--ray-address and --ray-gpus need --backend ray")
    if args.ray_gpus < 0:
        fail("--ray-gpus must be >= 0")
    if args.safelibero_root is not None:
        if args.level == "III":
            fail(
                "level III is ours: it exists only in the knows-drake benchmark, not in an "
                "original SafeLIBERO tree"
            )
        if not args.safelibero_root.is_dir():
            fail(f"--safelibero-root {args.safelibero_root} is not a directory")
    if args.solver.lower() not in solver_names():
        fail(f"unknown solver {args.solver!r}; choose one of {', '.join(solver_names())}")
    return EvaluationOptions(
        suite=args.suite,
        task=args.task,
        level=args.level,
        methods=methods,
        episodes=tuple(args.episodes),
        policy=args.policy,
        actions_per_chunk=actions_per_chunk,
        attention_unit=attention_unit,
        device=args.device,
        attention_kernels=args.attention_kernels,
        compile_mode=args.compile_mode,
        workers=args.workers,
        results=args.results,
        safelibero_root=args.safelibero_root,
        solver=args.solver,
        image_size=args.image_size or default_size,
        initial_normal=args.initial_normal,
        robot_body=args.robot_body,
        recovery_step=args.recovery_step,
        plant=args.plant,
        segmenter=args.segmenter,
        hidden_side=args.hidden_side,
        backend=args.backend,
        ray_address=args.ray_address,
        gpus_per_worker=args.ray_gpus,
    )


def add_watch_arguments(parser) -> None:
    """The options that watch episodes (knows_drake.visualization)."""
    parser.add_argument(
        "--meshcat", action="store_true",
        help="draw each episode live in Meshcat (the URL is printed): ellipsoids by role, "
        "separating planes, nominal and filtered actions",
    )  # fmt: skip
    parser.add_argument(
        "--meshcat-html", type=Path, metavar="PATH",
        help="save each episode's Meshcat recording as one self-contained HTML page; PATH may "
        "hold {stem} (method_suite_task_level_episode), added before the suffix when several "
        "episodes run",
    )  # fmt: skip
    parser.add_argument(
        "--video", type=Path, metavar="DIR",
        help="write one MP4 per episode into DIR: agent view and wrist with the ellipsoids, "
        "the attention and the named target, and a strip of barrier values; its frames are "
        "those that keep it within 12 %% of the episode's time (every step where the method "
        "renders its cameras anyway), played in real time",
    )  # fmt: skip


def watching(args) -> bool:
    return bool(args.meshcat or args.meshcat_html or args.video)


def watch_episodes(options: EvaluationOptions, args) -> None:
    """Runs the episodes of `options` not yet in its results file here, one at a time, each
    watched as `args` asks (Meshcat, its HTML recording, a video)."""
    html = args.meshcat_html
    several = len(options.methods) * len(options.episodes) > 1
    if html is not None and several and "{stem}" not in str(html):
        html = html.with_name(f"{html.stem}_{{stem}}{html.suffix}")
    visualization = EpisodeVisualization(
        meshcat=True if args.meshcat else None, html_path=html, video_dir=args.video
    )
    for path in run_watched(options=options, visualization=visualization):
        print(f"wrote {path}")


def main(argv=None) -> int:
    options = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    watch = argparse.ArgumentParser(add_help=False)
    add_watch_arguments(watch)
    watch_args, _ = watch.parse_known_args(argv)
    try:
        if watching(watch_args):
            watch_episodes(options, watch_args)  # then run() finds them all done
        results = run(options=options)
    except (FileNotFoundError, ValueError) as error:  # missing assets, bad tree, ...
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_summary(summarize(results)))
    print("\nfirst robot-object contact by robot part:")
    print(contact_parts_table([dataclasses.asdict(r) for r in results]))
    errored = [r for r in results if r.errored]
    for r in errored[:5]:
        print(f"  errored {r.method} {r.key}: {r.error}", file=sys.stderr)
    print(f"results: {options.results_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
