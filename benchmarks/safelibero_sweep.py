"""A sweep over SafeLIBERO cells (suite, task, level) x methods in one process pool.

`python -m knows_drake.run` runs one cell; this runs many, sharing the workers (a 16-core host
runs a whole table in minutes). Episodes go in chunks of one (cell, method) to a worker, which
keeps its scenes, so scenes are built once per worker and cell (knows_drake.evaluation's pool).
Results are appended to one JSON-lines file as chunks finish; a re-run skips the episodes
already there. The table printed
at the end (and by --table-only) is markdown: SR / CR / SSR per cell and method, with the two
collision rules apart; --by-level pools the cells of each level instead (the paper's Table 1).

    python benchmarks/safelibero_sweep.py --cells spatial:0:I,spatial:0:II,spatial:0:III \\
        --methods no_cbf,naive,tracked_oracle --episodes 20 --workers 16 --results sweep.jsonl
    python benchmarks/safelibero_sweep.py --policy idle --cells all:I,all:II --methods no_cbf \\
        --episodes 10 --results idle.jsonl        # the displacement rule's false positives
    python benchmarks/safelibero_sweep.py --table-only --results sweep.jsonl
    python benchmarks/safelibero_sweep.py --table-only --by-level --results sweep.jsonl
    python benchmarks/safelibero_sweep.py --table-only --results sweep.jsonl --figure table1.png
    python benchmarks/safelibero_sweep.py --backend ray --ray-address auto --workers 0 \
        --cells all:I,all:II --methods no_cbf,naive --results sweep.jsonl   # a Ray cluster
    python benchmarks/safelibero_sweep.py --backend ray --ray-address auto --workers 0 \
        --policy lerobot/pi05_libero_finetuned --policy-servers 8 --image-size 224 \
        --cells all:II --methods no_cbf --results pi05.jsonl   # pi0.5: 8 one-GPU servers
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

from knows_drake.benchmark import tasks
from knows_drake.benchmark.results import ResultsFile
from knows_drake.benchmark.tables import contact_parts_table, level_table, table
from knows_drake.evaluation import (
    EpisodeProgress,
    EvaluationOptions,
    add_backend_arguments,
    add_filter_setting_arguments,
    missing_attention_unit,
    pending_jobs,
    run_episodes,
)
from knows_drake.evaluation.policy_servers import start_policy_servers
from knows_drake.evaluation.runners import route_to_servers
from knows_drake.policies.loading import default_actions_per_chunk, vla_kind
from knows_drake.workers import connect_ray


def parse_cells(text: str) -> list[tuple[str, int, str]]:
    """knows_drake.benchmark.tasks.parse_cells, a bad item ending the command with its reason."""
    try:
        return tasks.parse_cells(text)
    except ValueError as error:
        raise SystemExit(str(error)) from None


def policy_servers(text: str | None) -> tuple[tuple[str, ...], int]:
    """--policy-servers: (the ws:// URLs given, 0) or ((), N servers to start)."""
    if not text:
        return (), 0
    if text.isdigit():
        if int(text) < 1:
            raise SystemExit("--policy-servers N: N must be at least 1")
        return (), int(text)
    urls = tuple(u.strip() for u in text.split(",") if u.strip())
    if not urls or not all(u.startswith(("ws://", "wss://")) for u in urls):
        raise SystemExit(f"--policy-servers {text!r}: give N, or ws://HOST:PORT,... URLs")
    return urls, 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="spatial:0:I,spatial:0:II,spatial:0:III")
    parser.add_argument("--methods", default="no_cbf,naive")
    parser.add_argument("--policy", default="expert")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per cell")
    parser.add_argument(
        "--first-episode", type=int, default=0, help="first episode (the house VLA's "
        "tables start at 30: an earlier checkpoint was trained on layouts 0..29)",
    )  # fmt: skip
    parser.add_argument("--chunk", type=int, default=5, help="episodes per worker job")
    parser.add_argument(
        "--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1),
        help="parallel jobs (processes, or Ray tasks in flight; 0 with --ray-address: one per "
        "CPU of the cluster)",
    )  # fmt: skip
    add_backend_arguments(parser)
    parser.add_argument(
        "--max-retries", type=int, default=1,
        help="--backend ray: resubmissions of a job whose worker or node died",
    )  # fmt: skip
    parser.add_argument(
        "--policy-servers", help="ws://HOST:PORT,... serving --policy, or N (--backend ray): "
        "start N servers of --policy as Ray actors of one GPU each; jobs go to them round-robin",
    )  # fmt: skip
    parser.add_argument(
        "--server-args", default="", help="more flags for started servers, e.g. "
        "'--attention-layer 9 --attention-head 0'",
    )  # fmt: skip
    parser.add_argument("--results", type=Path, default=Path("results/sweep.jsonl"))
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument(
        "--actions-per-chunk", type=int, default=None,
        help="VLA policies: actions executed per chunk (default: the backend's, as in run)",
    )  # fmt: skip
    add_filter_setting_arguments(parser)
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument(
        "--by-level", action="store_true", help="print the table pooled over each level's cells"
    )
    parser.add_argument(
        "--figure", type=Path, help="also draw SR / CR / SSR per level and method (Table 1, "
        "Wilson 95%% intervals) into this image, e.g. table1.png",
    )  # fmt: skip
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.actions_per_chunk is not None and args.actions_per_chunk < 1:
        raise SystemExit("--actions-per-chunk must be at least 1")
    if args.workers < (0 if args.ray_address else 1):
        raise SystemExit("--workers must be at least 1 (0 only with --ray-address)")
    if args.backend != "ray" and (args.ray_address or args.ray_gpus):
        raise SystemExit("--ray-address and --ray-gpus need --backend ray")
    if args.ray_gpus < 0 or args.max_retries < 0:
        raise SystemExit("--ray-gpus and --max-retries must be >= 0")
    servers, server_count = policy_servers(args.policy_servers)
    if server_count and args.backend != "ray":
        raise SystemExit("--policy-servers N starts Ray actors: it needs --backend ray")
    methods = tuple(args.methods.split(","))
    if problem := missing_attention_unit(args.policy, methods):
        raise SystemExit(problem)  # here, not once per episode in the workers
    chunked = vla_kind(args.policy) is not None
    executed = (
        (args.actions_per_chunk or default_actions_per_chunk(args.policy)) if chunked else None
    )
    results_file = ResultsFile(args.results)
    if not args.table_only:
        started = False
        if server_count:  # the servers first, in the Ray session the jobs then share
            started = connect_ray(args.ray_address, cpus=args.workers + server_count)
            _actors, servers = start_policy_servers(
                args.policy, server_count, server_args=tuple(shlex.split(args.server_args))
            )
            print(f"policy servers: {', '.join(servers)}", file=sys.stderr)
        episodes = tuple(range(args.first_episode, args.first_episode + args.episodes))
        jobs = []
        for suite, task, level in parse_cells(args.cells):
            options = EvaluationOptions(
                suite=suite, task=task, level=level, methods=methods, episodes=episodes,
                policy=args.policy, image_size=args.image_size, actions_per_chunk=executed,
                initial_normal=args.initial_normal, robot_body=args.robot_body,
                recovery_step=args.recovery_step, plant=args.plant,
                segmenter=args.segmenter, hidden_side=args.hidden_side,
                policy_servers=servers,
            )  # fmt: skip
            jobs += pending_jobs(options, results_file, chunk=args.chunk)
        jobs = route_to_servers(jobs)  # round-robin over the whole sweep, not per cell
        bar = EpisodeProgress(sum(len(job.scenarios) for job in jobs), "sweep")

        def lost(job, error):  # a job that could not run (e.g. a policy that fails to load)
            bar.bar.write(f"chunk failed: {type(error).__name__}: {error}", file=sys.stderr)

        try:
            run_episodes(
                jobs, workers=args.workers, results_file=results_file, on_result=bar.result,
                on_error=lost, backend=args.backend, ray_address=args.ray_address,
                gpus_per_worker=args.ray_gpus, max_retries=args.max_retries,
                on_retry=bar.retry,
            )  # fmt: skip
        finally:
            bar.close()
            if started:
                import ray  # lazy: Ray is optional (the ray extra)

                ray.shutdown()
    rows = []
    if args.results.exists():
        rows = [json.loads(line) for line in args.results.read_text().splitlines() if line]
    print(level_table(rows) if args.by_level else table(rows))
    print("\nFirst robot-object contact by robot part:\n")
    print(contact_parts_table(rows))
    if args.figure:
        from knows_drake.visualization.tables import table1_figure

        print(f"figure: {table1_figure(rows, args.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
