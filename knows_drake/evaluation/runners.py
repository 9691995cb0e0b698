"""From evaluation options to finished result rows: the policy system for a name, the episode
runner of each (method, policy, scene), reused within a process, and the episodes of a run
spread over the one worker pool with every finished row appended to the results file."""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections.abc import Iterable
from dataclasses import dataclass, field

from pydrake.systems.framework import LeafSystem
from tqdm import tqdm

from knows_drake.benchmark import scenarios as benchmark_scenarios
from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.benchmark.methods import METHODS, method_spec
from knows_drake.benchmark.results import EpisodeResult, ResultsFile, RowSetting
from knows_drake.benchmark.safelibero_original import SafeLiberoTree
from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram, attention_reader
from knows_drake.evaluation.episodes import EpisodeRunner
from knows_drake.evaluation.options import POLICIES, EvaluationOptions
from knows_drake.perception import TrackerConfig
from knows_drake.perception.learned import segmenter_setting
from knows_drake.policies.loading import (
    default_actions_per_chunk,
    house_attention_unit,
    load_vla,
    policy_weights,
    vla_kind,
)
from knows_drake.policies.scripted_expert import (
    ScriptedExpert,
    derive_plan,
    fixed_targets_from_scene,
)
from knows_drake.systems.idle_policy import IdlePolicy
from knows_drake.systems.scripted_expert import ScriptedExpertPolicy
from knows_drake.systems.vla_policy import VlaPolicy
from knows_drake.workers import JobLostError, run_jobs


def scenarios_for(options: EvaluationOptions):
    """The EpisodeScenarios of `options`' cell and episodes (ours, or an original tree's)."""
    if options.safelibero_root is not None:
        tree = SafeLiberoTree(options.safelibero_root)
        return benchmark_scenarios.original_episode_scenarios(
            tree, options.suite, options.task, options.level, episodes=options.episodes
        )
    return benchmark_scenarios.episode_scenarios(
        options.suite, options.task, options.level, episodes=options.episodes
    )


def missing_attention_unit(policy: str, methods: Iterable[str]) -> str | None:
    """Why `methods` cannot run on house-VLA checkpoint `policy`: one of them reads its
    attention and head selection chose no unit in it; None when they can (or it is no house
    checkpoint: other policies are checked where they load)."""
    reads_attention = any(METHODS[m].reads_attention for m in methods if m in METHODS)
    if not reads_attention or vla_kind(policy) != "house":
        return None
    if house_attention_unit(policy) is not None:
        return None
    return (
        f"method knows reads the attention unit that head selection writes into the checkpoint: "
        f"{policy} has none; run python -m knows_drake.select_heads --checkpoint {policy} --write"
    )


def result_setting(method: str, options: EvaluationOptions) -> RowSetting:
    """The RowSetting that rows of `method` run under `options` record: a results file's rows
    stand for an episode about to run only when they share it (run and the sweep resume so)."""
    actions = None
    if vla_kind(options.policy) is not None:
        actions = options.actions_per_chunk or default_actions_per_chunk(options.policy)
    filtered = method_spec(method).filtered
    normal = options.initial_normal if filtered else None
    body = options.robot_body if filtered else None
    recovery = options.recovery_step if filtered else None
    plant = options.plant if filtered else None
    tracked = method_spec(method).tracked
    segmenter = segmenter_setting(options.segmenter) if tracked else None
    hidden_side = options.hidden_side if tracked else None
    return RowSetting(
        method, options.policy, policy_weights(options.policy), actions, normal, body, segmenter,
        hidden_side, recovery, plant,
    )  # fmt: skip


@dataclass
class RunnerCache:
    """What one process keeps between episodes: scenes per (scene key, image size), loaded VLAs
    per (name, device, hooked layers, kernels) and episode runners per (method, options, scene).
    A LIBERO scene takes seconds to build, a VLA to load."""

    scenes: dict = field(default_factory=dict)
    vlas: dict = field(default_factory=dict)
    runners: dict = field(default_factory=dict)

    def scene(self, scenario, image_size: int):
        key = (scenario.scene_key, image_size)
        if key not in self.scenes:
            self.scenes[key] = benchmark_scenarios.make_scene(scenario, image_size=image_size)
        return self.scenes[key]

    def vla(self, name: str, *, device, hooked_layers, attention_kernels: str, compile_mode="none"):
        key = (name, device, hooked_layers, attention_kernels, compile_mode)
        if key not in self.vlas:
            if multiprocessing.parent_process() is not None:
                # A pool worker: one episode per core, no oversubscription. torch is loaded by
                # the VLA, so it is imported here only when one is.
                import torch

                torch.set_num_threads(1)
            self.vlas[key] = load_vla(
                name,
                device=device,
                hooked_layers=hooked_layers,
                attention=attention_kernels,
                compile_mode=compile_mode,
            )
        return self.vlas[key]

    def policy_system(
        self,
        name: str,
        scenario,
        scene,
        *,
        actions_per_chunk: int = 4,
        device=None,
        hooked_layers="all",
        attention_kernels: str = "sdpa",
        compile_mode: str = "none",
    ) -> LeafSystem:
        """The policy as a LeafSystem whose input ports are named after the scene's outputs."""
        if name == "idle":
            return IdlePolicy()
        if vla_kind(name) is not None:
            vla = self.vla(
                name, device=device, hooked_layers=hooked_layers,
                attention_kernels=attention_kernels, compile_mode=compile_mode,
            )  # fmt: skip
            return VlaPolicy(vla, scenario.instruction, actions_per_chunk=actions_per_chunk)
        if name != "expert":
            raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
        plan = derive_plan(scenario.bddl_file)
        benchmark_scenarios.reset_scene(scene, scenario)  # fixture targets need a laid-out scene
        return ScriptedExpertPolicy(
            ScriptedExpert(plan, fixed_targets=fixed_targets_from_scene(plan, scene))
        )

    def episode_runner(
        self, method: str, scenario, options: EvaluationOptions, policy_server: str | None = None
    ) -> EpisodeRunner:
        """The EpisodeRunner of `method` for `scenario`, built once per (method, policy,
        options, scene) and reused (its diagram is exported for on_step readers). With
        `policy_server` (a ws:// URL serving `options.policy`) the policy runs there."""
        spec = method_spec(method)
        key = (
            method,
            options.policy,
            options.actions_per_chunk,
            options.attention_unit,
            options.solver,
            options.image_size,
            options.initial_normal,
            options.robot_body,
            options.recovery_step,
            options.plant,
            options.segmenter,
            options.hidden_side,
            options.passive_attention,
            scenario.scene_key,
            policy_server,
        )
        if key in self.runners:
            return self.runners[key]
        scene = self.scene(scenario, options.image_size)
        # Every layer hooked for the house VLA (KNOWS reads one, head selection all); for pi0.5
        # only the unit's layer, if any (its hidden states are large).
        hooked = "all"
        if vla_kind(options.policy) == "pi05":
            hooked = (options.attention_unit[0],) if options.attention_unit else ()
        policy = self.policy_system(
            policy_server or options.policy, scenario, scene,
            actions_per_chunk=options.actions_per_chunk
            or default_actions_per_chunk(options.policy),
            device=options.device, hooked_layers=hooked,
            attention_kernels=options.attention_kernels, compile_mode=options.compile_mode,
        )  # fmt: skip
        kwargs = {}
        if spec.filtered:
            kwargs = dict(
                filter_config=libero_filter_config(
                    use_obstacle_velocity=spec.obstacle_velocity,
                    initial_normal=options.initial_normal,
                    robot_body=options.robot_body,
                    recovery_step=options.recovery_step,
                    plant=options.plant,
                ),
                solver=options.solver,
            )
        if spec.reads_attention or options.passive_attention:
            layer, head = options.attention_unit or (None, None)
            kwargs["read_grid"] = attention_reader(policy, layer=layer, head=head)
        if spec.tracked or options.passive_attention:
            kwargs["segmenter"] = options.segmenter
            kwargs["tracker_config"] = TrackerConfig(hidden_side=options.hidden_side)
        if options.passive_attention:
            kwargs["passive_attention"] = True
        diagram = MakeSafeLiberoDiagram(spec, scene, policy, **kwargs)
        self.runners[key] = EpisodeRunner(
            method, diagram, scene, options.policy, policy_weights(options.policy)
        )
        return self.runners[key]


_PROCESS_CACHE = RunnerCache()  # the cache of this process (each pool worker has its own)


def run_one(
    method: str, scenario, options: EvaluationOptions, policy_server: str | None = None
) -> EpisodeResult:
    """Runs one episode in this process (reusing its scenes); never raises for episode errors."""
    return _PROCESS_CACHE.episode_runner(method, scenario, options, policy_server).run(scenario)


def episode_runner(method: str, scenario, options: EvaluationOptions) -> EpisodeRunner:
    """This process's EpisodeRunner of `method` for `scenario` (for benchmarks that step
    episodes themselves)."""
    return _PROCESS_CACHE.episode_runner(method, scenario, options)


@dataclass(frozen=True)
class EpisodeJob:
    """Episodes of one method for the pool, run in order by one worker (which keeps their
    scenes): picklable, self-contained."""

    method: str
    scenarios: tuple
    options: EvaluationOptions
    policy_server: str | None = None  # one of options.policy_servers, where the policy runs


def _run_job(job: EpisodeJob) -> list[EpisodeResult]:
    return [
        run_one(job.method, scenario, job.options, job.policy_server) for scenario in job.scenarios
    ]


def lost_results(job: EpisodeJob, reason: str) -> list[EpisodeResult]:
    """Errored rows, built here from `job`, for episodes whose worker died on every attempt:
    in the setting of `job` (so a re-run skips them as it skips other errored episodes)."""
    setting = result_setting(job.method, job.options)
    return [
        EpisodeResult(
            key=scenario.key,
            method=job.method,
            policy=job.options.policy,
            suite=scenario.suite,
            task_index=scenario.task_index,
            level=scenario.level,
            episode=scenario.episode,
            success=False,
            collision_displacement=False,
            collision_contact=False,
            steps=0,
            first_displacement_step=None,
            first_contact_step=None,
            max_displacement_m=float("nan"),
            error=reason,
            actions_per_chunk=setting.actions_per_chunk,
            initial_normal=setting.initial_normal,
            robot_body=setting.robot_body,
            recovery_step=setting.recovery_step,
            plant=setting.plant,
            policy_weights=setting.policy_weights,
            segmenter=setting.segmenter,
            hidden_side=setting.hidden_side,
        )  # fmt: skip
        for scenario in job.scenarios
    ]


class EpisodeProgress:
    """The driver's one progress bar over a run or a sweep: episodes done (of the total),
    failed (errored rows), jobs retried after a lost worker, and the rate."""

    def __init__(self, total: int, desc: str = "episodes", *, disable: bool = False):
        self.failed = self.retried = 0
        self.bar = tqdm(total=total, desc=desc, unit="episode", disable=disable)
        self._show()

    def _show(self) -> None:
        self.bar.set_postfix(failed=self.failed, retried=self.retried, refresh=False)

    def result(self, result: EpisodeResult) -> None:
        self.failed += result.errored
        self._show()
        self.bar.update()

    def retry(self, _job, _error) -> None:
        self.retried += 1
        self._show()
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def run_episodes(
    jobs: Iterable[EpisodeJob],
    *,
    workers: int,
    results_file: ResultsFile,
    on_result=None,
    on_error=None,
    backend: str = "process",
    ray_address: str | None = None,
    gpus_per_worker: float = 0.0,
    max_retries: int = 1,
    on_retry=None,
) -> None:
    """Runs `jobs` over the worker pool; this process alone appends each finished row to
    `results_file` (so rows never interleave), then calls `on_result(result)` if given. A job
    that raises (episodes themselves never do) goes to `on_error(job, exception)` if given.

    `backend="ray"`: jobs are Ray tasks on the cluster at `ray_address` (knows_drake.workers);
    a job whose worker or node dies is resubmitted up to `max_retries` times (`on_retry(job,
    error)` each time), then its episodes are appended as errored rows with the reason."""

    def finished(_job, results: list[EpisodeResult]) -> None:
        for result in results:
            results_file.append(result)
            if on_result is not None:
                on_result(result)

    def failed(job, error: BaseException) -> None:
        if isinstance(error, JobLostError):
            finished(job, lost_results(job, f"{type(error).__name__}: {error}"))
        elif on_error is not None:
            on_error(job, error)
        else:
            raise error

    run_jobs(
        _run_job, jobs, workers=workers, on_result=finished, on_error=failed, backend=backend,
        ray_address=ray_address, gpus_per_job=gpus_per_worker, max_retries=max_retries,
        on_retry=on_retry,
    )  # fmt: skip


def pending_jobs(
    options: EvaluationOptions, results_file: ResultsFile, *, chunk: int = 1
) -> list[EpisodeJob]:
    """The episodes of `options` that `results_file` has no row for in the same setting, in
    jobs of up to `chunk` episodes of one method."""
    finished = results_file.finished()
    scenarios = scenarios_for(options)
    jobs = []
    for method in options.methods:
        setting = result_setting(method, options)
        todo = [s for s in scenarios if (setting, s.key) not in finished]
        jobs += [
            EpisodeJob(method, tuple(todo[i : i + chunk]), options)
            for i in range(0, len(todo), chunk)
        ]
    return route_to_servers(jobs)


def route_to_servers(jobs: list[EpisodeJob]) -> list[EpisodeJob]:
    """`jobs` with their options' policy servers handed out round-robin (unchanged without)."""
    routed = []
    for number, job in enumerate(jobs):
        servers = job.options.policy_servers
        if servers:
            job = dataclasses.replace(job, policy_server=servers[number % len(servers)])
        routed.append(job)
    return routed


def run(*, options: EvaluationOptions, progress: bool = True) -> list[EpisodeResult]:
    """Runs the episodes of `options` not yet in its results file; returns every result for
    these episodes (those found there included)."""
    results_file = ResultsFile(options.results_path)
    jobs = pending_jobs(options, results_file)
    bar = EpisodeProgress(
        sum(len(job.scenarios) for job in jobs),
        f"{options.suite}/{options.task} level {options.level}",
        disable=not progress,
    )
    try:
        run_episodes(
            jobs, workers=options.workers, results_file=results_file, on_result=bar.result,
            backend=options.backend, ray_address=options.ray_address,
            gpus_per_worker=options.gpus_per_worker, max_retries=options.max_retries,
            on_retry=bar.retry,
        )  # fmt: skip
    finally:
        bar.close()
    settings = {m: result_setting(m, options) for m in options.methods}
    keys = {(settings[m], s.key) for m in options.methods for s in scenarios_for(options)}
    return [r for key, r in results_file.finished().items() if key in keys]


def run_watched(*, options: EvaluationOptions, visualization) -> list:
    """Runs the episodes of `options` not yet in its results file in this process, one at a
    time, each through `visualization` (a knows_drake.visualization.EpisodeVisualization:
    Meshcat, its HTML recording, a video); their rows go to the results file as run() writes
    them. Returns the files the visualization wrote."""
    results_file = ResultsFile(options.results_path)
    for job in pending_jobs(options, results_file):
        for scenario in job.scenarios:
            runner = episode_runner(job.method, scenario, options)
            results_file.append(visualization.run(runner, scenario))
    return list(visualization.written)
