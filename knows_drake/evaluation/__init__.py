"""Evaluation: the benchmark's episodes under every method, as the run command, the sweep and
the notebooks use them.

- `EvaluationOptions`: one run (cell, methods, episodes, policy, filter settings);
- `EpisodeRunner`: the episode protocol over a built diagram;
- `RunnerCache`, `run_one`, `episode_runner`: policies, scenes and runners reused in a process;
- `run`, `run_episodes`, `pending_jobs`: episodes over the one worker pool (processes or Ray),
  each finished row appended to the resumable results file; `EpisodeProgress`, its bar.
"""

from knows_drake.evaluation.episodes import EpisodeRunner, privileged_targets
from knows_drake.evaluation.options import (
    POLICIES,
    EvaluationOptions,
    add_backend_arguments,
    add_filter_setting_arguments,
    episode_list,
)
from knows_drake.evaluation.runners import (
    EpisodeJob,
    EpisodeProgress,
    RunnerCache,
    episode_runner,
    missing_attention_unit,
    pending_jobs,
    result_setting,
    run,
    run_episodes,
    run_one,
    run_watched,
    scenarios_for,
)

__all__ = [
    "POLICIES",
    "EpisodeJob",
    "EpisodeProgress",
    "EpisodeRunner",
    "EvaluationOptions",
    "RunnerCache",
    "add_backend_arguments",
    "add_filter_setting_arguments",
    "episode_list",
    "episode_runner",
    "missing_attention_unit",
    "pending_jobs",
    "privileged_targets",
    "result_setting",
    "run",
    "run_episodes",
    "run_one",
    "run_watched",
    "scenarios_for",
]
