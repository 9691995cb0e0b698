"""The one worker pool: a function over many jobs, in this process, in spawned processes or as
tasks on a Ray cluster.

Every command that runs many episodes (the run command, the sweep, the expert benchmark, the
demonstration recorder) goes through `run_jobs`, so that results come back to the calling
process, which alone writes them. Workers are spawned, not forked: a forked worker that
inherits an EGL/OpenGL context fails to render ("Offscreen framebuffer is not complete").
Ray's workers are fresh processes too, started by each node's raylet.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

BACKENDS = ("process", "ray")
# Passed on to Ray's workers, whose environment is their node's `ray start`, not this process's.
FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "KNOWS_WORKERS_PID_DIR")
# Set, a Ray task writes its worker's PID to a file in this folder as it starts (for tests that
# kill a worker mid-job).
PID_DIR_ENV = "KNOWS_WORKERS_PID_DIR"


class JobLostError(RuntimeError):
    """A job whose worker or node died on every one of its attempts."""


def run_jobs(
    function: Callable[[Any], Any],
    jobs: Iterable,
    *,
    workers: int = 1,
    on_result: Callable[[Any, Any], None],
    on_error: Callable[[Any, BaseException], None] | None = None,
    backend: str = "process",
    ray_address: str | None = None,
    cpus_per_job: float = 1.0,
    gpus_per_job: float = 0.0,
    max_retries: int = 1,
    on_retry: Callable[[Any, BaseException], None] | None = None,
) -> None:
    """Calls `on_result(job, function(job))` in this process for every job as it finishes.

    With `workers` > 1 the jobs run in that many spawned processes, at most two per worker
    queued at a time (so a long sweep holds few pending futures); `function` and the jobs must
    then be picklable. A job that raises goes to `on_error(job, exception)` if given (the
    others go on), else the exception ends the call.

    `backend="ray"` runs each job as a Ray task (see `run_ray_jobs`) instead, on the cluster
    at `ray_address` ("auto", "HOST:PORT"; None: a local one of `workers` CPUs); the resources,
    `max_retries` and `on_retry` are Ray's alone (a process pool's dead worker ends the call)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "ray":
        run_ray_jobs(
            function, jobs, workers=workers, on_result=on_result, on_error=on_error,
            address=ray_address, cpus_per_job=cpus_per_job, gpus_per_job=gpus_per_job,
            max_retries=max_retries, on_retry=on_retry,
        )  # fmt: skip
        return
    if ray_address is not None:
        raise ValueError("ray_address is for backend='ray'")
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


def connect_ray(address: str | None, *, cpus: float = 1) -> bool:
    """Opens this process's Ray session unless one is open: connects to the cluster at `address`
    ("auto", "HOST:PORT"), or with None starts a local one of `cpus` CPUs; FORWARDED_ENV goes
    to the workers. True when it opened one (the caller then calls `ray.shutdown()`)."""
    import ray  # lazy: Ray is optional, not a dependency

    if ray.is_initialized():
        return False
    env = {name: os.environ[name] for name in FORWARDED_ENV if name in os.environ}
    settings: dict = dict(runtime_env={"env_vars": env})
    if address is None:
        settings.update(num_cpus=max(1, math.ceil(cpus)), include_dashboard=False)
    ray.init(address=address, **settings)
    return True


def _ray_task(function: Callable[[Any], Any], job: Any) -> Any:
    """What a Ray worker runs for one job."""
    if pid_dir := os.environ.get(PID_DIR_ENV):
        with open(os.path.join(pid_dir, str(os.getpid())), "w") as f:
            f.write(f"{os.getpid()}\n")
    return function(job)


def run_ray_jobs(
    function: Callable[[Any], Any],
    jobs: Iterable,
    *,
    workers: int,
    on_result: Callable[[Any, Any], None],
    on_error: Callable[[Any, BaseException], None] | None = None,
    address: str | None = None,
    cpus_per_job: float = 1.0,
    gpus_per_job: float = 0.0,
    max_retries: int = 1,
    on_retry: Callable[[Any, BaseException], None] | None = None,
) -> None:
    """`run_jobs` over Ray: each job one task declaring `cpus_per_job` CPUs and `gpus_per_job`
    GPUs, at most `workers` in flight (0: as many as the cluster's CPUs hold), results
    streamed back to this process as they finish.

    A job whose worker process or node dies is submitted again, up to `max_retries` times
    (`on_retry(job, error)` each time); after that it goes to `on_error(job, JobLostError(...))`
    (or ends the call). An exception raised by `function` is not retried: it goes to
    `on_error` as the process pool's do. Ray's workers are reused between tasks, so what a
    worker caches (scenes, policies) serves its later jobs. Without a Ray session already
    open, this connects to `address` (None: starts a local cluster of `workers` CPUs) with
    FORWARDED_ENV passed to the workers, and disconnects at the end (stopping a cluster it
    started). Ctrl-C (any exception) cancels the outstanding tasks before it propagates."""
    try:  # lazy: Ray is optional, not a dependency
        import ray
        from ray.exceptions import RayError, RayTaskError
    except ImportError:
        raise RuntimeError(
            "backend 'ray' needs Ray: pip install 'ray>=2.40' (or the package's ray extra)"
        ) from None
    if workers < 0 or (workers == 0 and address is None and not ray.is_initialized()):
        raise ValueError(f"workers must be at least 1 (0 only on a cluster), got {workers}")
    if cpus_per_job <= 0 or gpus_per_job < 0:
        raise ValueError("cpus_per_job must be > 0 and gpus_per_job >= 0")
    if max_retries < 0:
        raise ValueError(f"max_retries must be >= 0, got {max_retries}")
    jobs = list(jobs)
    started = connect_ray(address, cpus=workers * cpus_per_job)
    pending: dict = {}
    try:
        if workers == 0:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1) // cpus_per_job))
        # Retries are the driver's, not Ray's, so that they are counted and bounded here.
        task = ray.remote(num_cpus=cpus_per_job, num_gpus=gpus_per_job, max_retries=0)(_ray_task)
        function_ref = ray.put(function)
        queue = iter(jobs)
        exhausted = False
        while pending or not exhausted:
            while not exhausted and len(pending) < workers:
                job = next(queue, _END)
                if job is _END:
                    exhausted = True
                    break
                pending[task.remote(function_ref, job)] = (job, 0)
            if not pending:
                break
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job, attempt = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except RayTaskError as error:  # raised by `function`: not a fault of the worker
                    cause = error.cause if isinstance(error.cause, BaseException) else error
                    if on_error is None:
                        raise cause from None
                    on_error(job, cause)
                    continue
                except RayError as error:  # a dead worker or node
                    if attempt < max_retries:
                        if on_retry is not None:
                            on_retry(job, error)
                        pending[task.remote(function_ref, job)] = (job, attempt + 1)
                        continue
                    lost = JobLostError(
                        f"worker lost on all {attempt + 1} attempts: "
                        f"{type(error).__name__}: {str(error).splitlines()[0]}"
                    )
                    if on_error is None:
                        raise lost from error
                    on_error(job, lost)
                    continue
                on_result(job, result)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
