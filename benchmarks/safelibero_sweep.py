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
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from knows_drake.benchmark import tasks
from knows_drake.benchmark.results import ResultsFile
from knows_drake.benchmark.tables import level_table, table
from knows_drake.evaluation import (
    EvaluationOptions,
    missing_attention_unit,
    pending_jobs,
    run_episodes,
)
from knows_drake.policies.loading import default_actions_per_chunk, vla_kind


def parse_cells(text: str) -> list[tuple[str, int, str]]:
    """knows_drake.benchmark.tasks.parse_cells, a bad item ending the command with its reason."""
    try:
        return tasks.parse_cells(text)
    except ValueError as error:
        raise SystemExit(str(error)) from None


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
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    parser.add_argument("--results", type=Path, default=Path("results/sweep.jsonl"))
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument(
        "--actions-per-chunk", type=int, default=None,
        help="VLA policies: actions executed per chunk (default: the backend's, as in run)",
    )  # fmt: skip
    parser.add_argument(
        "--initial-normal", choices=("separating", "centre"), default="separating",
        help="filtered methods: where a new obstacle's normal starts (run's option of that "
        "name; recorded in each row, and resuming skips only rows of the same setting)",
    )  # fmt: skip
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
    methods = tuple(args.methods.split(","))
    if problem := missing_attention_unit(args.policy, methods):
        raise SystemExit(problem)  # here, not once per episode in the workers
    chunked = vla_kind(args.policy) is not None
    executed = (
        (args.actions_per_chunk or default_actions_per_chunk(args.policy)) if chunked else None
    )
    results_file = ResultsFile(args.results)
    if not args.table_only:
        episodes = tuple(range(args.first_episode, args.first_episode + args.episodes))
        jobs = []
        for suite, task, level in parse_cells(args.cells):
            options = EvaluationOptions(
                suite=suite, task=task, level=level, methods=methods, episodes=episodes,
                policy=args.policy, image_size=args.image_size, actions_per_chunk=executed,
                initial_normal=args.initial_normal,
            )  # fmt: skip
            jobs += pending_jobs(options, results_file, chunk=args.chunk)
        start_time, finished = time.perf_counter(), 0

        def progress(_result):
            nonlocal finished
            finished += 1
            print(
                f"{time.perf_counter() - start_time:7.0f} s  {finished} episodes", file=sys.stderr
            )

        def lost(job, error):  # a job that could not run (e.g. a policy that fails to load)
            print(f"chunk failed: {type(error).__name__}: {error}", file=sys.stderr)

        run_episodes(
            jobs, workers=args.workers, results_file=results_file, on_result=progress,
            on_error=lost,
        )  # fmt: skip
    rows = []
    if args.results.exists():
        rows = [json.loads(line) for line in args.results.read_text().splitlines() if line]
    print(level_table(rows) if args.by_level else table(rows))
    if args.figure:
        from knows_drake.visualization.tables import table1_figure

        print(f"figure: {table1_figure(rows, args.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
