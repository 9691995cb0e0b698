"""The benchmark scripts' episode jobs: run in this process or in a pool of spawned workers, and
their JSON-lines results read back (a re-run skips the episodes already there)."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path


def read_results(path: Path) -> list[dict]:
    """The records of a JSON-lines file, none where it does not exist."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            with contextlib.suppress(json.JSONDecodeError):  # a line cut short by a kill
                records.append(json.loads(line))
    return records


def run_jobs(function, jobs, workers: int, finished) -> None:
    """`finished(function(job))` for every job, in this process or in `workers` spawned ones
    (forked workers inherit MuJoCo/EGL state and fail to render), at most 2 x workers queued
    at once."""
    if workers <= 1:
        for job in jobs:
            finished(function(job))
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        pending, queue = set(), list(jobs)
        while queue or pending:
            while queue and len(pending) < 2 * workers:
                pending.add(pool.submit(function, queue.pop(0)))
            completed, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in completed:
                finished(future.result())
