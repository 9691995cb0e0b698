"""Episodes per second of the process pool and of the Ray backend at N workers, on the same cells,
and what Ray adds per episode.

For each N: the pending episodes run once in the process pool (spawned processes; N = 1 runs in
this process, as `--workers 1` does) and once as Ray tasks on a local cluster of N CPUs (or the
cluster at --ray-address), each into a fresh results file, every worker building its own
scenes. Ray's session start is timed apart (a sweep pays it once). The per-task overhead is the
time each of N worker slots spends per task on no-op tasks carrying the same jobs through the
same loop (200 of them, N in flight).

    python benchmarks/ray_throughput.py                     # 1 and 2 workers, 4 episodes
    python benchmarks/ray_throughput.py --workers 4,8,16 --episodes 12 --chunk 3 \
        --cells spatial:0:II,spatial:1:II,object:0:II,goal:0:II     # the 16-core GPU host
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from knows_drake.benchmark import tasks
from knows_drake.benchmark.results import ResultsFile
from knows_drake.evaluation import EvaluationOptions, pending_jobs, run_episodes, runners
from knows_drake.workers import connect_ray, run_jobs


def _noop(_job) -> list:
    return []


def timed_run(jobs, *, workers: int, backend: str, address: str | None, folder: Path) -> float:
    """Wall seconds for `jobs` into a fresh results file; checks every episode came back."""
    runners._PROCESS_CACHE = runners.RunnerCache()  # N = 1 runs here: no scenes carried over
    results = ResultsFile(folder / f"{backend}_{workers}.jsonl")
    start = time.perf_counter()
    run_episodes(jobs, workers=workers, results_file=results, backend=backend, ray_address=address)
    wall = time.perf_counter() - start
    rows = results.results()
    expected = sum(len(job.scenarios) for job in jobs)
    if len(rows) != expected or any(row.errored for row in rows):
        raise SystemExit(f"{backend} at {workers} workers: {len(rows)} rows of {expected}")
    return wall


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="spatial:0:II", help="suite:task:level,...")
    parser.add_argument("--methods", default="no_cbf")
    parser.add_argument("--policy", default="expert")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per cell")
    parser.add_argument("--first-episode", type=int, default=6)
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    parser.add_argument("--chunk", type=int, default=1, help="episodes per job (run's: 1)")
    parser.add_argument("--ray-address", help="an existing cluster (default: a local one)")
    arguments = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        counts = [int(n) for n in arguments.workers.split(",")]
        cells = tasks.parse_cells(arguments.cells)
    except ValueError as error:
        raise SystemExit(f"bad --workers or --cells: {error}") from None
    if not counts or min(counts) < 1 or min(arguments.episodes, arguments.chunk) < 1:
        raise SystemExit("--workers, --episodes and --chunk must be at least 1")
    episodes = tuple(range(arguments.first_episode, arguments.first_episode + arguments.episodes))
    methods = tuple(arguments.methods.split(","))
    jobs = []
    with tempfile.TemporaryDirectory() as empty:
        nothing = ResultsFile(Path(empty) / "none.jsonl")
        for suite, task, level in cells:
            options = EvaluationOptions(
                suite=suite, task=task, level=level, methods=methods, episodes=episodes,
                policy=arguments.policy,
            )  # fmt: skip
            jobs += pending_jobs(options, nothing, chunk=arguments.chunk)
    total = sum(len(job.scenarios) for job in jobs)
    print(f"{total} episodes ({arguments.cells}, {arguments.methods}, {arguments.policy}), "
          f"{len(jobs)} jobs, {os.cpu_count()} CPUs", file=sys.stderr)  # fmt: skip

    import ray  # lazy: Ray is optional (the ray extra)

    lines = [
        "| workers | process ep/s | Ray ep/s | Ray / process | Ray start s "
        "| Ray overhead ms/episode |",
        "|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        for n in counts:
            process_s = timed_run(
                jobs, workers=n, backend="process", address=None, folder=Path(folder)
            )
            start = time.perf_counter()
            connect_ray(arguments.ray_address, cpus=n)
            ray_start_s = time.perf_counter() - start
            try:
                ray_s = timed_run(jobs, workers=n, backend="ray", address=None, folder=Path(folder))
                noops = jobs * max(1, 200 // len(jobs))  # enough tasks for a steady mean
                start = time.perf_counter()
                run_jobs(_noop, noops, workers=n, backend="ray", on_result=lambda *_: None)
                overhead_ms = (time.perf_counter() - start) / len(noops) * 1e3 * n
            finally:
                ray.shutdown()
            lines.append(
                f"| {n} | {total / process_s:.3f} | {total / ray_s:.3f} | "
                f"{process_s / ray_s:.2f} | {ray_start_s:.1f} | {overhead_ms:.1f} |"
            )
            print(lines[-1], file=sys.stderr)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
