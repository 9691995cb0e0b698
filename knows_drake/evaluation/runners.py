"""From evaluation options to finished result rows: the policy system for a name, the episode
runner of each (method, policy, scene), reused within a process, and the episodes of a run
spread over the one worker pool with every finished row appended to the results file."""

from __future__ import annotations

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
from knows_drake.workers import run_jobs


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
    normal = options.initial_normal if method_spec(method).filtered else None
    return RowSetting(method, options.policy, policy_weights(options.policy), actions, normal)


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

    def vla(self, name: str, *, device, hooked_layers, attention_kernels: str):
        key = (name, device, hooked_layers, attention_kernels)
        if key not in self.vlas:
            if multiprocessing.parent_process() is not None:
                # A pool worker: one episode per core, no oversubscription. torch is loaded by
                # the VLA, so it is imported here only when one is.
                import torch

                torch.set_num_threads(1)
            self.vlas[key] = load_vla(
                name, device=device, hooked_layers=hooked_layers, attention=attention_kernels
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
    ) -> LeafSystem:
        """The policy as a LeafSystem whose input ports are named after the scene's outputs."""
        if name == "idle":
            return IdlePolicy()
        if vla_kind(name) is not None:
            vla = self.vla(
                name, device=device, hooked_layers=hooked_layers,
                attention_kernels=attention_kernels,
            )  # fmt: skip
            return VlaPolicy(vla, scenario.instruction, actions_per_chunk=actions_per_chunk)
        if name != "expert":
            raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
        plan = derive_plan(scenario.bddl_file)
        benchmark_scenarios.reset_scene(scene, scenario)  # fixture targets need a laid-out scene
        return ScriptedExpertPolicy(
            ScriptedExpert(plan, fixed_targets=fixed_targets_from_scene(plan, scene))
        )

    def episode_runner(self, method: str, scenario, options: EvaluationOptions) -> EpisodeRunner:
        """The EpisodeRunner of `method` for `scenario`, built once per (method, policy,
        options, scene) and reused (its diagram is exported for on_step readers)."""
        spec = method_spec(method)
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
        if key in self.runners:
            return self.runners[key]
        scene = self.scene(scenario, options.image_size)
        # Every layer hooked for the house VLA (KNOWS reads one, head selection all); for pi0.5
        # only the unit's layer, if any (its hidden states are large).
        hooked = "all"
        if vla_kind(options.policy) == "pi05":
            hooked = (options.attention_unit[0],) if options.attention_unit else ()
        policy = self.policy_system(
            options.policy, scenario, scene,
            actions_per_chunk=options.actions_per_chunk
            or default_actions_per_chunk(options.policy),
            device=options.device, hooked_layers=hooked,
            attention_kernels=options.attention_kernels,
        )  # fmt: skip
        kwargs = {}
        if spec.filtered:
            kwargs = dict(
                filter_config=libero_filter_config(
                    use_obstacle_velocity=spec.obstacle_velocity,
                    initial_normal=options.initial_normal,
                ),
                solver=options.solver,
            )
        if spec.reads_attention:
            layer, head = options.attention_unit or (None, None)
            kwargs["read_grid"] = attention_reader(policy, layer=layer, head=head)
        diagram = MakeSafeLiberoDiagram(spec, scene, policy, **kwargs)
        self.runners[key] = EpisodeRunner(
            method, diagram, scene, options.policy, policy_weights(options.policy)
        )
        return self.runners[key]


_PROCESS_CACHE = RunnerCache()  # the cache of this process (each pool worker has its own)


def run_one(method: str, scenario, options: EvaluationOptions) -> EpisodeResult:
    """Runs one episode in this process (reusing its scenes); never raises for episode errors."""
    return _PROCESS_CACHE.episode_runner(method, scenario, options).run(scenario)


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


def _run_job(job: EpisodeJob) -> list[EpisodeResult]:
    return [run_one(job.method, scenario, job.options) for scenario in job.scenarios]


def run_episodes(
    jobs: Iterable[EpisodeJob],
    *,
    workers: int,
    results_file: ResultsFile,
    on_result=None,
    on_error=None,
) -> None:
    """Runs `jobs` over the worker pool; this process alone appends each finished row to
    `results_file` (so rows never interleave), then calls `on_result(result)` if given. A job
    that raises (episodes themselves never do) goes to `on_error(job, exception)` if given."""

    def finished(_job, results: list[EpisodeResult]) -> None:
        for result in results:
            results_file.append(result)
            if on_result is not None:
                on_result(result)

    run_jobs(_run_job, jobs, workers=workers, on_result=finished, on_error=on_error)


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
    return jobs


def run(*, options: EvaluationOptions, progress: bool = True) -> list[EpisodeResult]:
    """Runs the episodes of `options` not yet in its results file; returns every result for
    these episodes (those found there included)."""
    results_file = ResultsFile(options.results_path)
    jobs = pending_jobs(options, results_file)
    bar = tqdm(
        total=sum(len(job.scenarios) for job in jobs),
        desc=f"{options.suite}/{options.task} level {options.level}",
        unit="episode",
        disable=not progress,
    )
    run_episodes(
        jobs, workers=options.workers, results_file=results_file, on_result=lambda _: bar.update()
    )
    bar.close()
    settings = {m: result_setting(m, options) for m in options.methods}
    keys = {(settings[m], s.key) for m in options.methods for s in scenarios_for(options)}
    return [r for key, r in results_file.finished().items() if key in keys]
