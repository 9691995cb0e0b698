"""The one worker pool: a function over many jobs, in this process or in spawned processes.

Every command that runs many episodes (the run command, the sweep, the expert benchmark, the
demonstration recorder) goes through `run_jobs`, so that results come back to the calling
process, which alone writes them. Workers are spawned, not forked: a forked worker that
inherits an EGL/OpenGL context fails to render ("Offscreen framebuffer is not complete").
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any


def run_jobs(
    function: Callable[[Any], Any],
    jobs: Iterable,
    *,
    workers: int = 1,
    on_result: Callable[[Any, Any], None],
    on_error: Callable[[Any, BaseException], None] | None = None,
) -> None:
    """Calls `on_result(job, function(job))` in this process for every job as it finishes.

    With `workers` > 1 the jobs run in that many spawned processes, at most two per worker
    queued at a time (so a long sweep holds few pending futures); `function` and the jobs must
    then be picklable. A job that raises goes to `on_error(job, exception)` if given (the
    others go on), else the exception ends the call."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    jobs = list(jobs)
    if workers == 1:
        for job in jobs:
            try:
                result = function(job)
            except Exception as error:  # noqa: BLE001 - reported to on_error, or re-raised
                if on_error is None:
                    raise
                on_error(job, error)
                continue
            on_result(job, result)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        pending: dict = {}
        queue = iter(jobs)
        exhausted = False
        while pending or not exhausted:
            while not exhausted and len(pending) < 2 * workers:
                job = next(queue, _END)
                if job is _END:
                    exhausted = True
                    break
                pending[pool.submit(function, job)] = job
            if not pending:
                break
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                job = pending.pop(future)
                try:
                    result = future.result()
                except Exception as error:  # noqa: BLE001 - reported to on_error, or re-raised
                    if on_error is None:
                        for other in pending:
                            other.cancel()
                        raise
                    on_error(job, error)
                    continue
                on_result(job, result)


_END = object()
