"""The Ray backend of the worker pool, on real Ray clusters (no mocks): run_jobs' retries and
errors on a local cluster, the run command's rows under Ray equal to the process pool's (a
local cluster, and two nodes started on localhost with `ray start`), a worker killed while it
runs an episode job retried with no row lost or doubled, and a house-VLA policy server started
as a Ray actor with episodes routed to it. Every Ray process a test starts is stopped by PID."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from knows_drake.benchmark.results import ResultsFile
from knows_drake.evaluation import EpisodeJob, EvaluationOptions, pending_jobs, result_setting
from knows_drake.evaluation.runners import lost_results, route_to_servers
from knows_drake.run import parse_args
from knows_drake.workers import PID_DIR_ENV, JobLostError, run_jobs

from .benchmark_scripts import load_script

ray = pytest.importorskip(
    "ray", reason="the Ray backend's tests need Ray: pip install 'ray>=2.40' (the ray extra)"
)

REPOSITORY = Path(__file__).resolve().parent.parent
RAY = Path(sys.executable).with_name("ray")
EPISODES = "0,6"  # two short expert episodes (about 100 steps each)
TIMING = ("wall_s", "filter_ms_median")  # the only fields two runs of an episode may differ in


# --- flags and plumbing (no cluster) -----------------------------------------------------------


def test_run_flags_reach_the_options():
    options = parse_args(
        ["--policy", "expert", "--method", "no_cbf", "--backend", "ray", "--ray-address",
         "auto", "--workers", "0", "--ray-gpus", "0.5"]
    )  # fmt: skip
    assert (options.backend, options.ray_address, options.workers) == ("ray", "auto", 0)
    assert options.gpus_per_worker == 0.5
    assert parse_args(["--policy", "expert"]).backend == "process"


@pytest.mark.parametrize(
    "argv",
    [
        ["--ray-address", "auto"],  # an address needs the ray backend
        ["--backend", "ray", "--workers", "0"],  # 0 workers only on a cluster
        ["--backend", "dask"],
        ["--backend", "ray", "--ray-gpus", "-1"],
    ],
)
def test_run_refuses_bad_backend_flags(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(["--policy", "expert", *argv])
    assert exit_info.value.code == 2
    assert "error:" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--ray-address", "auto"], "need --backend ray"),
        (["--policy-servers", "2"], "needs --backend ray"),
        (["--backend", "ray", "--policy-servers", "http://x"], "give N, or ws://"),
        (["--backend", "ray", "--workers", "0"], "0 only with --ray-address"),
    ],
)
def test_sweep_refuses_bad_backend_flags(argv, message, tmp_path):
    sweep = load_script("safelibero_sweep.py")
    with pytest.raises(SystemExit, match=message):
        sweep.main([*argv, "--results", str(tmp_path / "r.jsonl")])
    assert sweep.policy_servers("ws://a:1, ws://b:2") == (("ws://a:1", "ws://b:2"), 0)
    assert sweep.policy_servers("3") == ((), 3)


def test_run_jobs_refuses_an_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        run_jobs(abs, [1], on_result=print, backend="dask")
    with pytest.raises(ValueError, match="ray_address is for backend='ray'"):
        run_jobs(abs, [1], on_result=print, ray_address="auto")


def test_jobs_go_round_robin_to_the_policy_servers(tmp_path):
    options = EvaluationOptions(
        policy="house", methods=("no_cbf",), episodes=(0, 1, 2), results=tmp_path / "r.jsonl",
        policy_servers=("ws://a:1", "ws://b:2"),
    )  # fmt: skip
    jobs = pending_jobs(options, ResultsFile(options.results_path))
    assert [job.policy_server for job in jobs] == ["ws://a:1", "ws://b:2", "ws://a:1"]
    assert route_to_servers(jobs[:1]) == jobs[:1]


def test_lost_episodes_are_errored_rows_that_a_rerun_skips(tmp_path):
    options = EvaluationOptions(
        policy="expert", methods=("no_cbf", "naive"), episodes=(0, 1), results=tmp_path / "r.jsonl"
    )
    results = ResultsFile(options.results_path)
    jobs = pending_jobs(options, results, chunk=2)
    for job in jobs:
        for row in lost_results(job, "JobLostError: worker lost on all 2 attempts"):
            assert row.errored and row.setting == result_setting(job.method, options)
            results.append(row)
    assert pending_jobs(options, results) == []
    assert all(r.error.startswith("JobLostError") for r in results.results())


# --- run_jobs on a local Ray cluster ---------------------------------------------------------


@pytest.fixture(scope="module")
def local_ray():
    """One Ray session of this process (2 CPUs) for the in-process tests; run_jobs uses it and
    leaves it open."""
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"MUJOCO_GL": "egl"}})
    # Functions of this module travel by value: Ray's workers cannot import a test module.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def _square_or_fail(job):
    kind, value = job
    if kind == "raise":
        raise KeyError(value)
    if kind == "die":  # the worker process dies: on every attempt
        os._exit(1)
    if kind == "die_once":  # dies on its first attempt only (value: a marker file)
        if not os.path.exists(value):
            Path(value).touch()
            os._exit(1)
        return "survived"
    return value * value


@pytest.mark.slow
def test_run_jobs_on_ray_streams_results_retries_dead_workers_and_reports_errors(
    local_ray, tmp_path
):
    marker = str(tmp_path / "died_once")
    jobs = [("ok", 2), ("raise", "boom"), ("die", 0), ("die_once", marker), ("ok", 3)]
    results, errors, retries = {}, {}, []
    run_jobs(
        _square_or_fail, jobs, workers=2, backend="ray", max_retries=1,
        on_result=lambda job, result: results.__setitem__(job, result),
        on_error=lambda job, error: errors.__setitem__(job, error),
        on_retry=lambda job, error: retries.append((job, type(error).__name__)),
    )  # fmt: skip
    assert results == {("ok", 2): 4, ("ok", 3): 9, ("die_once", marker): "survived"}
    assert isinstance(errors[("raise", "boom")], KeyError)  # the job's own exception, not retried
    assert isinstance(errors[("die", 0)], JobLostError)
    assert "all 2 attempts" in str(errors[("die", 0)])
    assert sorted(retries) == sorted(
        [(("die", 0), "WorkerCrashedError"), (("die_once", marker), "WorkerCrashedError")]
    )
    assert ray.is_initialized()  # a session it did not open stays open
    with pytest.raises(JobLostError):  # without on_error a lost job ends the call
        run_jobs(_square_or_fail, [("die", 0)], workers=1, backend="ray", max_retries=0,
                 on_result=print)  # fmt: skip


@pytest.mark.slow
def test_a_policy_server_actor_serves_the_episodes_routed_to_it(local_ray, tmp_path):
    """One house-VLA server (CPU, localhost) as a Ray actor; a short episode routed to it runs
    there, and its row names the house VLA, not the server."""
    from knows_drake.evaluation import run_episodes, scenarios_for
    from knows_drake.evaluation.policy_servers import start_policy_servers
    from knows_drake.policies.loading import policy_weights

    actors, urls = start_policy_servers("house", 1, gpus_per_server=0)
    try:
        assert len(urls) == 1 and urls[0].startswith("ws://")
        options = EvaluationOptions(
            policy="house", methods=("no_cbf",), episodes=(0,), policy_servers=tuple(urls),
            results=tmp_path / "r.jsonl",
        )  # fmt: skip
        (scenario,) = scenarios_for(options)
        short = dataclasses.replace(scenario, max_steps=8)  # a few chunks are enough here
        (job,) = route_to_servers([EpisodeJob("no_cbf", (short,), options)])
        assert job.policy_server == urls[0]
        results = ResultsFile(options.results_path)
        run_episodes([job], workers=1, results_file=results, backend="ray")
        (row,) = results.results()
        assert row.error == "" and row.steps == 8
        assert (row.policy, row.policy_weights) == ("house", policy_weights("house"))
    finally:
        for actor in actors:
            ray.kill(actor)


# --- the run command under Ray -------------------------------------------------------------------


def _run_command(results: Path, *extra: str, env=None, wait=True):
    argv = [
        sys.executable, "-m", "knows_drake.run", "--policy", "expert", "--method", "no_cbf",
        "--episodes", EPISODES, "--results", str(results), *extra,
    ]  # fmt: skip
    # Ray's memory monitor kills workers at 95 % of the machine's memory, which the other pytest
    # worker's scenes can reach on a small CI host; a retry it causes is not what these test.
    environment = {
        **os.environ, "MUJOCO_GL": "egl", "RAY_memory_monitor_refresh_ms": "0", **(env or {})
    }  # fmt: skip
    process = subprocess.Popen(
        argv, cwd=REPOSITORY, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
    )  # fmt: skip
    if not wait:
        return process
    return _finish(process)


def _finish(process, timeout=300):
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
        pytest.fail(f"the run command timed out:\n{err[-3000:]}")
    assert process.returncode == 0, err[-3000:]
    return out, err


def _rows(path: Path) -> dict[str, dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    keyed = {row["key"]: {k: v for k, v in row.items() if k not in TIMING} for row in rows}
    assert len(keyed) == len(rows), "a row appears twice"
    return keyed


@pytest.fixture(scope="module")
def process_rows(tmp_path_factory):
    """The process pool's rows of the episodes (one in-process worker), run once per session
    even when pytest-xdist spreads this module over several workers."""
    from filelock import FileLock  # lazy: installed with Ray, which this module may skip without

    # Under xdist the workers' base folders share a parent of this session's own.
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent
    path = shared / "ray_backend_process_rows.jsonl"
    with FileLock(f"{path}.lock"):
        if not path.exists():
            partial = tmp_path_factory.mktemp("process") / "rows.jsonl"
            _run_command(partial, "--workers", "1")
            partial.replace(path)
    rows = _rows(path)
    assert sorted(rows) == ["spatial/0/II/0", "spatial/0/II/6"]
    assert not any(row["error"] for row in rows.values())
    return rows


@pytest.mark.slow
def test_run_on_a_local_ray_cluster_matches_the_process_pool(process_rows, tmp_path):
    path = tmp_path / "rows.jsonl"
    _, err = _run_command(path, "--backend", "ray", "--workers", "2")
    assert _rows(path) == process_rows
    assert "failed=0, retried=0" in err


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _processes_mentioning(text: str) -> list[int]:
    """PIDs whose command line holds `text` (this test's unique Ray folder)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


@pytest.fixture
def two_node_cluster(tmp_path):
    """A head and a second node on localhost, one CPU each (`ray start --block`, each in its
    own process group); both groups, and anything left holding this cluster's folder, are
    killed at the end, even on failure."""
    port = _free_port()
    # Unique, it identifies this cluster's processes; short, for Ray's AF_UNIX socket paths.
    folder = Path(tempfile.mkdtemp(prefix="kdray", dir="/tmp"))
    # Ray's memory monitor off: it kills workers once the whole machine passes 95 % of its
    # memory, which the other pytest worker's scenes can push it to; the test kills its own.
    env = {
        **os.environ, "MUJOCO_GL": "egl", "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_memory_monitor_refresh_ms": "0",
    }  # fmt: skip
    common = ["--num-cpus=1", "--block", "--disable-usage-stats"]
    head = [
        str(RAY), "start", "--head", f"--port={port}", f"--temp-dir={folder}",
        "--include-dashboard=false", f"--dashboard-agent-listen-port={_free_port()}", *common,
    ]  # fmt: skip
    node = [
        str(RAY), "start", f"--address=127.0.0.1:{port}",
        f"--dashboard-agent-listen-port={_free_port()}", *common,
    ]  # fmt: skip
    starters = []
    try:
        log = open(tmp_path / "ray_start.log", "w")  # noqa: SIM115 - closed below
        starters.append(subprocess.Popen(head, env=env, stdout=log, stderr=log,
                                         start_new_session=True))  # fmt: skip
        _wait_for_nodes(port, 1, tmp_path, starters)
        starters.append(subprocess.Popen(node, env=env, stdout=log, stderr=log,
                                         start_new_session=True))  # fmt: skip
        _wait_for_nodes(port, 2, tmp_path, starters)
        yield f"127.0.0.1:{port}", folder
    finally:
        for starter in reversed(starters):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(starter.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5  # for both: `ray start --block` cleans up on SIGTERM
        for starter in starters:
            try:
                starter.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(starter.pid, signal.SIGKILL)
                starter.wait()
        deadline = time.monotonic() + 5
        while _processes_mentioning(str(folder)) and time.monotonic() < deadline:
            time.sleep(0.5)
        for pid in _processes_mentioning(str(folder)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        log.close()
        shutil.rmtree(folder, ignore_errors=True)


def _wait_for_nodes(port: int, count: int, tmp_path, starters, timeout=120):
    """Waits until the cluster at `port` has `count` live nodes (asked by a short driver)."""
    script = (
        "import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); "
        "print(sum(n['Alive'] for n in ray.nodes()))"
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and all(s.poll() is None for s in starters):
        try:
            probe = subprocess.run(
                [sys.executable, "-c", script, f"127.0.0.1:{port}"], capture_output=True,
                text=True, timeout=30,
            )  # fmt: skip
        except subprocess.TimeoutExpired:
            continue
        if probe.returncode == 0 and probe.stdout.strip().splitlines()[-1:] == [str(count)]:
            return
        time.sleep(1)
    log = (tmp_path / "ray_start.log").read_text()[-3000:]
    pytest.fail(f"the cluster did not reach {count} nodes:\n{log}")


@pytest.mark.slow
def test_two_node_cluster_survives_a_killed_worker_with_every_row_once(
    two_node_cluster, process_rows, tmp_path
):
    """Two episodes on two one-CPU nodes; the worker of the first task to start is killed 3 s
    into its job: the job runs again, and the file holds each episode once, equal to the
    process pool's row."""
    address, _ = two_node_cluster
    pids = tmp_path / "pids"
    pids.mkdir()
    path = tmp_path / "rows.jsonl"
    process = _run_command(
        path, "--backend", "ray", "--ray-address", address, "--workers", "2",
        env={PID_DIR_ENV: str(pids)}, wait=False,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while not any(pids.iterdir()) and time.monotonic() < deadline:
            assert process.poll() is None, process.communicate()[1][-3000:]
            time.sleep(0.2)
        victim = int(min(pids.iterdir(), key=lambda p: p.stat().st_mtime).name)
        time.sleep(3)
        assert not path.exists()  # the killed job is still running: no row yet
        os.kill(victim, signal.SIGKILL)
        _, err = _finish(process)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert _rows(path) == process_rows
    assert "failed=0, retried=1" in err
    assert len(list(pids.iterdir())) >= 2  # the retry ran in another worker process


@pytest.mark.slow
def test_ctrl_c_cancels_the_tasks_and_stops_the_local_cluster(tmp_path):
    """SIGINT to a run on a local Ray it started, once a task runs: the command ends promptly,
    writes no row, and leaves no process of its cluster behind."""
    folder = Path(tempfile.mkdtemp(prefix="kdint", dir="/tmp"))  # Ray's temp root for this run
    pids = tmp_path / "pids"
    pids.mkdir()
    path = tmp_path / "rows.jsonl"
    process = _run_command(
        path, "--backend", "ray", "--workers", "1",
        env={PID_DIR_ENV: str(pids), "RAY_TMPDIR": str(folder)}, wait=False,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        while not any(pids.iterdir()) and time.monotonic() < deadline:
            assert process.poll() is None, process.communicate()[1][-3000:]
            time.sleep(0.2)
        assert any(folder.iterdir()), "Ray did not use RAY_TMPDIR"
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
        assert process.returncode != 0 and "KeyboardInterrupt" in err
        assert not path.exists()
        deadline = time.monotonic() + 20
        while _processes_mentioning(str(folder)) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert _processes_mentioning(str(folder)) == [], "Ray processes left running"
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        for pid in _processes_mentioning(str(folder)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(folder, ignore_errors=True)
