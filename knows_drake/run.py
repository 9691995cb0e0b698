"""The main entry point: run SafeLIBERO episodes with a policy and a safety method.

    python -m knows_drake.run --level II
    python -m knows_drake.run --suite spatial --task 0 --level II --method naive --episodes 5 \\
        --policy expert
    python -m knows_drake.run --level III --policy runs/house_vla/policy  # a checkpoint folder
    python -m knows_drake.run --level III --method knows --policy lerobot/pi05_libero_finetuned \\
        --attention-unit 9,0                                     # pi0.5 (weights in the cache)
    python -m knows_drake.run --safelibero-root /path/to/SafeLIBERO/libero/libero --level I

Policies: `house` (default) is the house VLA checkpoint shipped in the package, run in receding
horizon (`--actions-per-chunk` of each chunk, default 4 of 8); a folder holding a house-VLA
checkpoint works the same way; a lerobot pi0.5 checkpoint (a folder or a hub id such as
lerobot/pi05_libero_finetuned) runs 5 of each 50-action chunk by default, at 224 px; a
ws://host:port policy server (python -m knows_drake.policies.server) runs remotely; `expert` is
the privileged scripted expert; `idle` holds still. KNOWS reads the house VLA's selected
attention unit from its checkpoint; for pi0.5 give it with --attention-unit LAYER,HEAD.

Each finished episode is appended as one JSON line to the results file (default
results/<suite>_<task>_<level>.jsonl); a re-run skips the episodes already there. A summary table
of SR / CR / SSR per method ends the run. `--workers N` runs episodes in N processes.
"""

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from knows_drake.policies.loading import (
    VLA_DEFAULTS,
    default_actions_per_chunk,
    policy_weights,
    vla_kind,
)
from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS

LEVELS = ("I", "II", "III")
SUITES = ("spatial", "object", "goal", "long")
# tracked_oracle and knows render the cameras; knows needs a VLA policy (house or a checkpoint).
# *_static: the velocity ablation (obstacles held where they are seen, no extrapolation);
# tracked_oracle_static measures it free of attention errors, with any policy.
# tracked_obstacle: the tracked ellipsoid of the benchmark's obstacle alone (an ablation between
# naive and tracked_oracle).
METHODS = (
    "no_cbf",
    "naive",
    "tracked_oracle",
    "knows",
    "tracked_oracle_static",
    "knows_static",
    "tracked_obstacle",
)
ATTENTION_METHODS = ("knows", "knows_static")
# house: the shipped house VLA; idle: holds still (measures the displacement rule's false alarms).
# House-VLA and pi0.5 checkpoints, hub ids and ws:// policy servers are accepted too
# (knows_drake.policies.loading).
POLICIES = ("house", "expert", "idle")


@dataclass(frozen=True)
class RunOptions:
    suite: str = "spatial"
    task: int = 0
    level: str = "II"
    methods: tuple[str, ...] = ("no_cbf", "naive")
    episodes: tuple[int, ...] = tuple(range(5))
    policy: str = "house"
    actions_per_chunk: int | None = None  # of a VLA's chunk; None: VLA_DEFAULTS for its backend
    attention_unit: tuple[int, int] | None = None  # (layer, head) KNOWS reads; None: the config's
    device: str | None = None  # of the VLA; None: cuda for pi0.5 when present, else cpu
    # pi0.5's attention kernels: "sdpa" (fused) or lerobot's "eager"; the same actions within
    # bf16 rounding, and eager was the faster on an H100 (benchmarks/RESULTS.md, pi0.5 latency).
    attention_kernels: str = "sdpa"
    workers: int = 1
    results: Path | None = None
    safelibero_root: Path | None = None
    solver: str = "osqp"
    image_size: int = 128
    # Where a new obstacle's virtual normal starts (CbfQpConfig.initial_normal); "centre"
    # reproduces the results recorded before 2026-12-19.
    initial_normal: str = "separating"

    @property
    def results_path(self) -> Path:
        if self.results is not None:
            return self.results
        source = "original_" if self.safelibero_root else ""
        return Path("results") / f"{source}{self.suite}_{self.task}_{self.level}.jsonl"


def episode_list(text: str) -> tuple[int, ...]:
    """'5' -> episodes 0..4; '10-19' -> 10..19; '3,7,9' -> those."""
    try:
        if "-" in text:
            first, last = (int(x) for x in text.split("-"))
            return tuple(range(first, last + 1))
        if "," in text:
            return tuple(int(x) for x in text.split(","))
        return tuple(range(int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--episodes {text!r}: give a count (5), a range (10-19) or a list (3,7,9)"
        ) from None


def parse_args(argv=None) -> RunOptions:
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
    parser.add_argument("--workers", type=int, default=1, help="parallel episode processes")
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
    parser.add_argument(
        "--initial-normal", choices=("separating", "centre"), default="separating",
        help="where each new obstacle's virtual normal starts: the best separating hyperplane's "
        "or along c_R - c_O (the results recorded before 2026-12-19)",
    )  # fmt: skip
    args = parser.parse_args(argv)

    def fail(message):
        parser.error(message)  # one line, exit status 2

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
    reads_attention = any(m in ATTENTION_METHODS for m in methods)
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
    if args.workers < 1:
        fail("--workers must be at least 1")
    if args.safelibero_root is not None:
        if args.level == "III":
            fail(
                "level III is ours: it exists only in the knows-drake benchmark, not in an "
                "original SafeLIBERO tree"
            )
        if not args.safelibero_root.is_dir():
            fail(f"--safelibero-root {args.safelibero_root} is not a directory")
    from knows_drake.cbf import solver_names

    if args.solver.lower() not in solver_names():
        fail(f"unknown solver {args.solver!r}; choose one of {', '.join(solver_names())}")
    return RunOptions(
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
        workers=args.workers,
        results=args.results,
        safelibero_root=args.safelibero_root,
        solver=args.solver,
        image_size=args.image_size or default_size,
        initial_normal=args.initial_normal,
    )


def missing_attention_unit(policy: str, methods) -> str | None:
    """Why `methods` cannot run on house-VLA checkpoint `policy`: one of them reads its
    attention and head selection chose no unit in it; None when they can (or it is no house
    checkpoint: the pi0.5 and policy checks are parse_args')."""
    from knows_drake.policies.loading import house_attention_unit

    if not set(methods) & set(ATTENTION_METHODS) or vla_kind(policy) != "house":
        return None
    if house_attention_unit(policy) is not None:
        return None
    return (
        f"method knows reads the attention unit that head selection writes into the checkpoint: "
        f"{policy} has none; run python -m knows_drake.diagrams.select_heads --checkpoint "
        f"{policy} --write"
    )


def scenarios_for(options: RunOptions):
    from knows_drake.benchmark import scenarios

    if options.safelibero_root is not None:
        from knows_drake.benchmark.safelibero_original import SafeLiberoTree

        tree = SafeLiberoTree(options.safelibero_root)
        return scenarios.original_episode_scenarios(
            tree, options.suite, options.task, options.level, episodes=options.episodes
        )
    return scenarios.episode_scenarios(
        options.suite, options.task, options.level, episodes=options.episodes
    )


# Per process: one scene per (scene key, image size) and one runner per (method, policy, solver,
# image size, scene key); a LIBERO scene takes seconds to build.
_SCENES: dict = {}
_RUNNERS: dict = {}


_VLAS: dict = {}  # per process: (name, device, hooked layers, kernels) -> loaded VLA (shared)


def make_policy_system(
    name: str,
    scenario,
    scene,
    *,
    actions_per_chunk: int = 4,
    device=None,
    hooked_layers="all",
    attention_kernels: str = "sdpa",
):
    """The policy as a LeafSystem whose input ports are named after the scene's outputs
    (`attention_kernels`: pi0.5's, see RunOptions)."""
    if name == "idle":
        from knows_drake.systems.idle_policy import IdlePolicy

        return IdlePolicy()
    if vla_kind(name) is not None:
        from knows_drake.policies.loading import load_vla
        from knows_drake.systems.vla_policy import VlaPolicy

        key = (name, device, hooked_layers, attention_kernels)
        if key not in _VLAS:
            import multiprocessing

            import torch

            if multiprocessing.parent_process() is not None:
                torch.set_num_threads(1)  # a pool worker: one episode per core, no oversubscription
            _VLAS[key] = load_vla(
                name, device=device, hooked_layers=hooked_layers, attention=attention_kernels
            )
        return VlaPolicy(_VLAS[key], scenario.instruction, actions_per_chunk=actions_per_chunk)
    if name != "expert":
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
    from knows_drake.benchmark.scenarios import reset_scene
    from knows_drake.policies.scripted_expert import (
        ScriptedExpert,
        derive_plan,
        fixed_targets_from_scene,
    )
    from knows_drake.systems.scripted_expert import ScriptedExpertPolicy

    plan = derive_plan(scenario.bddl_file)
    reset_scene(scene, scenario)  # fixture targets are read from a laid-out scene
    return ScriptedExpertPolicy(
        ScriptedExpert(plan, fixed_targets=fixed_targets_from_scene(plan, scene))
    )


def episode_runner(method: str, scenario, options: RunOptions):
    """The EpisodeRunner of `method` for `scenario` in this process, built once per (method,
    policy, options, scene) and reused (its diagram is exported for on_step readers)."""
    from knows_drake.benchmark.scenarios import make_scene
    from knows_drake.diagrams.safelibero import (
        EpisodeRunner,
        MakeSafeLiberoDiagram,
        attention_reader,
        libero_filter_config,
    )

    key = (
        method,
        options.policy,
        options.actions_per_chunk,
        options.attention_unit,
        options.solver,
        options.image_size,
        options.initial_normal,
        scenario.scene_key,
    )
    actions_per_chunk = options.actions_per_chunk or default_actions_per_chunk(options.policy)
    if key not in _RUNNERS:
        scene_key = (scenario.scene_key, options.image_size)
        if scene_key not in _SCENES:
            _SCENES[scene_key] = make_scene(scenario, image_size=options.image_size)
        scene = _SCENES[scene_key]
        # Every layer hooked for the house VLA (KNOWS reads one, head selection all); for pi0.5
        # only the unit's layer, if any (its hidden states are large).
        hooked = "all"
        if vla_kind(options.policy) == "pi05":
            hooked = (options.attention_unit[0],) if options.attention_unit else ()
        policy = make_policy_system(
            options.policy, scenario, scene, actions_per_chunk=actions_per_chunk,
            device=options.device, hooked_layers=hooked,
            attention_kernels=options.attention_kernels,
        )  # fmt: skip
        kwargs = {}
        if method != "no_cbf":
            filter_config = libero_filter_config(
                use_obstacle_velocity=not method.endswith("_static"),
                initial_normal=options.initial_normal,
            )
            kwargs = dict(filter_config=filter_config, solver=options.solver)
        if method in ATTENTION_METHODS:
            layer, head = options.attention_unit or (None, None)
            kwargs["read_grid"] = attention_reader(policy, layer=layer, head=head)
        diagram = MakeSafeLiberoDiagram(method.removesuffix("_static"), scene, policy, **kwargs)
        _RUNNERS[key] = EpisodeRunner(
            method, diagram, scene, options.policy, policy_weights(options.policy)
        )
    return _RUNNERS[key]


def result_setting(method: str, options: RunOptions):
    """The RowSetting that rows of `method` run under `options` record: a results file's rows
    stand for an episode about to run only when they share it (run and the sweep resume so)."""
    from knows_drake.benchmark.metrics import RowSetting

    actions = None
    if vla_kind(options.policy) is not None:
        actions = options.actions_per_chunk or default_actions_per_chunk(options.policy)
    normal = None if method == "no_cbf" else options.initial_normal
    return RowSetting(method, options.policy, policy_weights(options.policy), actions, normal)


def run_one(method: str, scenario, options: RunOptions):
    """Runs one episode in this process (reusing its scenes); never raises for episode errors."""
    return episode_runner(method, scenario, options).run(scenario)


def run(*, options: RunOptions, progress: bool = True):
    """Runs the episodes not yet in the results file; returns all results for these episodes."""
    from tqdm import tqdm

    from knows_drake.benchmark.metrics import ResultsFile

    results_file = ResultsFile(options.results_path)
    finished = results_file.finished()
    scenarios = scenarios_for(options)
    settings = {m: result_setting(m, options) for m in options.methods}
    todo = [
        (m, s) for m in options.methods for s in scenarios if (settings[m], s.key) not in finished
    ]
    bar = tqdm(
        total=len(todo),
        desc=f"{options.suite}/{options.task} level {options.level}",
        unit="episode",
        disable=not progress,
    )
    if options.workers == 1:
        for method, scenario in todo:
            result = run_one(method, scenario, options)
            results_file.append(result)
            bar.update()
    else:
        import multiprocessing

        # spawn: forked workers that inherit an OpenGL context fail to render (NOTES.md).
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(options.workers, mp_context=context) as pool:
            futures = [pool.submit(run_one, m, s, options) for m, s in todo]
            for future in as_completed(futures):
                results_file.append(future.result())
                bar.update()
    bar.close()
    keys = {(settings[m], s.key) for m in options.methods for s in scenarios}
    return [r for key, r in results_file.finished().items() if key in keys]


def main(argv=None) -> int:
    options = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.benchmark.metrics import format_summary, summarize

    try:
        results = run(options=options)
    except (FileNotFoundError, ValueError) as error:  # missing assets, bad tree, ...
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_summary(summarize(results)))
    errored = [r for r in results if r.errored]
    for r in errored[:5]:
        print(f"  errored {r.method} {r.key}: {r.error}", file=sys.stderr)
    print(f"results: {options.results_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
