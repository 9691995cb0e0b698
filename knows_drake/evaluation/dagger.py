"""DAgger rounds under the safety filters: the current policy drives, the scripted expert labels.

One round's recording: the policy (a house-VLA checkpoint) runs SafeLIBERO episodes through
the filtered diagram of each method it will face (`tracked_oracle`, `knows`, ...; the same
`MakeSafeLiberoDiagram` and `EpisodeRunner` evaluation uses), with our benchmark's obstacles at
each level, on training layouts: layout L is the layout LIBERO's placement sampler draws
after env.seed(SAMPLED_LAYOUT_SEED + L) (as `demos --layouts sampled` draws them), with the
obstacle placed by the benchmark's rules seeded by L, and L >= 50, so that neither the objects'
layout nor the obstacle's draws are an evaluation episode's (those use LIBERO's fixed init
states 0..49). Every visited state is a frame, labelled with the action the scripted expert
would take from there (`ExpertLabeller`: it re-enters its phase machine whenever its own state
no longer fits what is observed); the policy's own (filtered) action is what the arm executes.
Frames have the demonstrations' format (both cameras as the policy sees them, the 8-D state,
the 7-D action label, the instruction) plus `expert.phase` (the phase the label came from) and
`expert.reentered` (1 where the expert re-entered at that frame), and train beside them:

    python -m knows_drake.evaluation.dagger --policy CHECKPOINT --methods tracked_oracle,knows \\
        --levels I,II,III --episodes 4 --out data/dagger_round1
    python -m knows_drake.train --data data/demos_dart05 --data data/dagger_round1 \\
        --init-from CHECKPOINT --out runs/round1

Episodes succeed or fail as the policy makes them: all are kept (the labels are the point).
Like the demonstrations the work is cut into shards (one task, level and method, a few
layouts), each written as its own LeRobotDataset and kept in `<out>.shards` with a marker until
the end, so a killed run started again with the same arguments redoes only unfinished shards;
then the shards are joined into `<out>`, beside `knows_drake_dagger_results.jsonl` (one
EpisodeResult per episode, the evaluation's format: success and both collision rules on these
training layouts) and `knows_drake_dagger.json` (the round's arguments, per method and level
the episodes, successes, collisions, frames and re-entries, and the dataset's fingerprint).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from knows_drake.benchmark.methods import method_spec
from knows_drake.benchmark.scenarios import layout_scenarios
from knows_drake.benchmark.tasks import LEVELS, safelibero_task
from knows_drake.evaluation.options import EvaluationOptions
from knows_drake.evaluation.runners import episode_runner, missing_attention_unit
from knows_drake.policies.demos import (
    FPS,
    IMAGE_KEYS,
    SAMPLED_LAYOUT_SEED,
    features,
    fingerprint,
    scene_proprio_state,
)
from knows_drake.policies.loading import policy_weights, vla_kind
from knows_drake.policies.scripted_expert import ExpertLabeller, ScriptedExpert, derive_plan
from knows_drake.values import AGENTVIEW, WRIST
from knows_drake.workers import run_jobs

logger = logging.getLogger(__name__)

# The shipped house VLA's six tasks (suite, SafeLIBERO task index).
HOUSE_TASKS = (("spatial", 0), ("spatial", 1), ("object", 0), ("object", 1), ("object", 3),
               ("goal", 0))  # fmt: skip
DEFAULT_METHODS = ("tracked_oracle", "knows")
FIRST_TRAINING_LAYOUT = 50  # evaluation's episodes are 0..49
DEFAULT_FIRST_LAYOUT = 1000  # clear of the demonstrations' sampled layouts (100..144)
REPO_ID = "knows-drake/dagger"
SUMMARY = "knows_drake_dagger.json"
RESULTS = "knows_drake_dagger_results.jsonl"
_SHARD_DONE = "knows_drake_shard.json"


def dagger_features(image_size: int, video: bool = False) -> dict:
    """The demonstrations' features plus the expert's phase and re-entry flag per frame."""
    return {
        **features(image_size, video),
        "expert.phase": {"dtype": "float32", "shape": (1,), "names": None},
        "expert.reentered": {"dtype": "float32", "shape": (1,), "names": None},
    }


# --------------------------------------------------------------------------- training layouts

_STANDARD_SCENES: dict = {}  # per process: the obstacle-free scene of the last task


def sampled_layout_row(libero_suite: str, name: str, layout: int) -> np.ndarray:
    """The state row (as LIBERO's init files store them) of the standard task's layout that
    LIBERO's placement sampler draws after env.seed(SAMPLED_LAYOUT_SEED + layout)."""
    from knows_drake.sim.libero_scene import LiberoScene  # lazy: robosuite, seconds
    from knows_drake.sim.libero_setup import task_bddl_file

    key = (libero_suite, name)
    if key not in _STANDARD_SCENES:
        for old in _STANDARD_SCENES.values():
            old.close()
        _STANDARD_SCENES.clear()
        _STANDARD_SCENES[key] = LiberoScene(task_bddl_file(libero_suite, name), cameras=())
    scene = _STANDARD_SCENES[key]
    scene.reset(None, seed=SAMPLED_LAYOUT_SEED + layout, settle_steps=0)
    return np.array(scene.mujoco_state())


def training_scenarios(suite: str, task_index: int, level: str, layouts) -> tuple:
    """The EpisodeScenarios of training layouts `layouts` (each >= 50) of a SafeLIBERO task
    and level: LIBERO's sampled layout with the benchmark's obstacle (module docstring)."""
    layouts = tuple(int(layout) for layout in layouts)
    if any(layout < FIRST_TRAINING_LAYOUT for layout in layouts):
        raise ValueError(
            f"training layouts must be >= {FIRST_TRAINING_LAYOUT} (0..49 are the evaluation's "
            f"episodes), got {layouts}"
        )
    task = safelibero_task(suite, task_index, "II" if level == "III" else level)
    rows = {layout: sampled_layout_row(task.libero_suite, task.name, layout) for layout in layouts}
    return layout_scenarios(suite, task_index, level, rows)


# --------------------------------------------------------------------------- one episode


@dataclass
class DaggerEpisode:
    """One recorded episode: the evaluation's result row, its frames and the labeller's tally."""

    result: object  # knows_drake.benchmark.results.EpisodeResult
    frames: list[dict]
    reentries: int
    reasons: list[str]


def dagger_episode(
    method: str, scenario, options: EvaluationOptions, *, max_steps: int | None = None
) -> DaggerEpisode:
    """Runs `scenario` with `options.policy` through `method`'s diagram (this process's
    EpisodeRunner, as evaluation builds it) and labels every frame (module docstring).
    `max_steps` cuts the episode shorter than the benchmark's limit."""
    runner = episode_runner(method, scenario, options)
    if max_steps is not None:
        scenario = dataclasses.replace(scenario, max_steps=min(max_steps, scenario.max_steps))
    plan = derive_plan(scenario.bddl_file)
    frames: list[dict] = []
    labeller: list = []  # the episode's ExpertLabeller, built once the scene is laid out

    def record(scene) -> None:
        expert_labeller = labeller[0]
        before = expert_labeller.reentries
        action = expert_labeller.label(scene.X_WE(), scene.gripper_qpos(), scene.object_poses())
        frames.append(
            {
                IMAGE_KEYS["agentview"]: np.array(scene.rgb(AGENTVIEW)),
                IMAGE_KEYS["wrist"]: np.array(scene.rgb(WRIST)),
                "observation.state": scene_proprio_state(scene).astype(np.float32),
                "action": np.asarray(action, dtype=np.float32),
                "expert.phase": np.array([expert_labeller.labelled_phase], dtype=np.float32),
                "expert.reentered": np.array(
                    [float(expert_labeller.reentries > before)], dtype=np.float32
                ),
                "task": scenario.instruction,
            }
        )

    def on_start(scene, _context) -> None:
        labeller.append(ExpertLabeller(ScriptedExpert.from_scene(plan, scene)))
        record(scene)

    def on_step(step, scene, _context) -> None:
        # The last state of an episode has no action after it: no frame.
        if step < scenario.max_steps and not scene.success():
            record(scene)

    result = runner.run(scenario, on_start=on_start, on_step=on_step)
    return DaggerEpisode(
        result=result,
        frames=frames,
        reentries=labeller[0].reentries if labeller else 0,
        reasons=labeller[0].reasons if labeller else [],
    )


# --------------------------------------------------------------------------- a round


@dataclass(frozen=True)
class DaggerJob:
    """One shard: one task, level and method, some training layouts (picklable)."""

    shard: Path
    policy: str
    method: str
    suite: str
    task_index: int
    level: str
    layouts: tuple[int, ...]
    image_size: int = 128
    max_steps: int | None = None
    actions_per_chunk: int | None = None
    device: str | None = None
    video: bool = False

    def key(self) -> list:
        """What a finished shard's marker must match to be reused."""
        return [self.policy, policy_weights(self.policy), self.method, self.suite,
                self.task_index, self.level, list(self.layouts), self.image_size, self.max_steps,
                self.actions_per_chunk, self.video]  # fmt: skip


def _finished_shard(job: DaggerJob) -> dict | None:
    marker = job.shard / _SHARD_DONE
    if not marker.is_file():
        return None
    record = json.loads(marker.read_text())
    return record if record.get("job") == job.key() else None


def record_shard(job: DaggerJob) -> dict:
    """Runs and writes one shard's episodes as a LeRobotDataset; returns its marker record:
    per episode the result row, frames and re-entries."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # lazy: lerobot imports torch

    shutil.rmtree(job.shard, ignore_errors=True)  # unfinished, or from another job
    options = EvaluationOptions(
        policy=job.policy, image_size=job.image_size, actions_per_chunk=job.actions_per_chunk,
        device=job.device,
    )  # fmt: skip
    dataset, episodes = None, []
    for scenario in training_scenarios(job.suite, job.task_index, job.level, job.layouts):
        episode = dagger_episode(job.method, scenario, options, max_steps=job.max_steps)
        if episode.frames:
            if dataset is None:
                dataset = LeRobotDataset.create(
                    REPO_ID, fps=FPS, features=dagger_features(job.image_size, job.video),
                    root=job.shard, use_videos=job.video, robot_type="panda",
                    image_writer_threads=4,
                )  # fmt: skip
            for frame in episode.frames:
                dataset.add_frame(frame)
            dataset.save_episode()
        episodes.append(
            {
                "result": json.loads(episode.result.to_json()),
                "frames": len(episode.frames),
                "reentries": episode.reentries,
                "reasons": episode.reasons,
            }
        )
    if dataset is not None:
        dataset.finalize()
    job.shard.mkdir(parents=True, exist_ok=True)
    record = {"job": job.key(), "episodes": episodes}
    (job.shard / _SHARD_DONE).write_text(json.dumps(record))
    return record


def _has_frames(record: dict) -> bool:
    return any(episode["frames"] for episode in record["episodes"])


def round_summary(jobs, records) -> dict:
    """Per method and level: episodes, successes, collisions (either rule), frames, re-entries,
    errored episodes."""
    cells: dict = defaultdict(lambda: defaultdict(int))
    for job in jobs:
        cell = cells[f"{job.method}/{job.level}"]
        for episode in records[job.shard]["episodes"]:
            result = episode["result"]
            cell["episodes"] += 1
            cell["successes"] += bool(result["success"])
            cell["collisions"] += bool(
                result["collision_displacement"] or result["collision_contact"]
            )
            cell["safe_successes"] += bool(
                result["success"]
                and not (result["collision_displacement"] or result["collision_contact"])
            )
            cell["frames"] += episode["frames"]
            cell["reentries"] += episode["reentries"]
            cell["errored"] += bool(result["error"])
    return {name: dict(cell) for name, cell in sorted(cells.items())}


def record_round(
    root,
    *,
    policy: str,
    methods=DEFAULT_METHODS,
    levels=LEVELS,
    tasks=HOUSE_TASKS,
    episodes: int = 4,
    first_layout: int = DEFAULT_FIRST_LAYOUT,
    image_size: int = 128,
    max_steps: int | None = None,
    actions_per_chunk: int | None = None,
    device: str | None = None,
    video: bool = False,
    workers: int = 1,
    episodes_per_shard: int = 2,
    progress: bool = True,
) -> dict:
    """Records one DAgger round into a new LeRobotDataset at `root` (module docstring):
    `episodes` training layouts per task and level, from `first_layout` on, each run with
    every method in `methods`. Returns the summary written to `<root>/knows_drake_dagger.json`.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.aggregate import aggregate_datasets  # lazy: lerobot imports torch

    if vla_kind(policy) != "house":
        raise ValueError(f"DAgger trains the house VLA: {policy!r} is no house-VLA checkpoint")
    for method in methods:
        if not method_spec(method).filtered:
            logger.warning("method %s has no filter: its episodes are the policy's alone", method)
    problem = missing_attention_unit(policy, methods)
    if problem:
        raise ValueError(problem)
    if first_layout < FIRST_TRAINING_LAYOUT:
        raise ValueError(
            f"first_layout must be >= {FIRST_TRAINING_LAYOUT} (0..49 are the evaluation's)"
        )
    root = Path(root)
    shards_root = root.with_name(root.name + ".shards")
    if root.exists():
        if (root / SUMMARY).exists() or not shards_root.is_dir():
            raise ValueError(f"{root} exists: give a new folder for the round")
        shutil.rmtree(root)  # an aggregation cut short: its shards are all still there
    layouts = range(first_layout, first_layout + episodes)
    jobs = []
    for suite, task_index in tasks:
        for level in levels:
            for method in methods:
                for first in range(0, episodes, episodes_per_shard):
                    jobs.append(
                        DaggerJob(
                            shards_root / f"{len(jobs):04d}", policy, method, suite, task_index,
                            level, tuple(layouts[first : first + episodes_per_shard]),
                            image_size, max_steps, actions_per_chunk, device, video,
                        )
                    )  # fmt: skip
    records = {job.shard: _finished_shard(job) for job in jobs}
    records = {shard: record for shard, record in records.items() if record is not None}
    todo = [job for job in jobs if job.shard not in records]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="shard", disable=not progress)

    def finished(job, record) -> None:
        records[job.shard] = record
        bar.update()

    run_jobs(record_shard, todo, workers=workers, on_result=finished)
    bar.close()
    kept = [job.shard for job in jobs if _has_frames(records[job.shard])]
    if not kept:
        raise ValueError("no episode recorded a frame: nothing to write")
    aggregate_datasets([REPO_ID] * len(kept), REPO_ID, roots=kept, aggr_root=root)
    with (root / RESULTS).open("w") as out:
        for job in jobs:
            for episode in records[job.shard]["episodes"]:
                out.write(json.dumps(episode["result"]) + "\n")
    summary = {
        "policy": policy,
        "policy_weights": policy_weights(policy),
        "methods": list(methods),
        "levels": list(levels),
        "tasks": [f"{suite}:{task}" for suite, task in tasks],
        "layouts": [first_layout, first_layout + episodes - 1],
        "image_size": image_size,
        "max_steps": max_steps,
        "actions_per_chunk": actions_per_chunk,
        "video": video,
        "cells": round_summary(jobs, records),
        "fingerprint": fingerprint(root),
    }
    (root / SUMMARY).write_text(json.dumps(summary, indent=1))
    shutil.rmtree(shards_root, ignore_errors=True)
    return summary


def _items(text: str) -> list[str]:
    return [item for item in text.split(",") if item]


def _tasks(text: str) -> list[tuple[str, int]]:
    tasks = []
    for item in _items(text):
        suite, _, index = item.partition(":")
        if not index.isdigit():
            raise argparse.ArgumentTypeError(f"--tasks: {item!r} is not suite:task (spatial:0)")
        tasks.append((suite, int(index)))
    return tasks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", required=True, help="house-VLA checkpoint folder, or house")
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the round")
    parser.add_argument("--methods", type=_items, default=list(DEFAULT_METHODS))
    parser.add_argument("--levels", type=_items, default=list(LEVELS))
    parser.add_argument(
        "--tasks", type=_tasks, default=list(HOUSE_TASKS),
        help="suite:task, comma-separated (default: the shipped house VLA's six tasks)",
    )  # fmt: skip
    parser.add_argument("--episodes", type=int, default=4, help="training layouts per cell")
    parser.add_argument(
        "--first-layout", type=int, default=DEFAULT_FIRST_LAYOUT,
        help=f"first training layout (>= {FIRST_TRAINING_LAYOUT}); another round takes others",
    )  # fmt: skip
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--max-steps", type=int, help="cut episodes short (default: benchmark)")
    parser.add_argument("--actions-per-chunk", type=int, help="default: the house VLA's 8")
    parser.add_argument("--device", help="the VLA's device (default: cpu)")
    parser.add_argument("--video", action="store_true", help="AV1 videos instead of PNGs")
    parser.add_argument("--workers", type=int, default=1, help="spawned episode processes")
    parser.add_argument("--episodes-per-shard", type=int, default=2)
    args = parser.parse_args(argv)
    unknown = set(args.levels) - set(LEVELS)
    if unknown:
        parser.error(f"unknown level(s) {sorted(unknown)}")
    started = time.perf_counter()
    try:
        summary = record_round(
            args.out, policy=args.policy, methods=args.methods, levels=args.levels,
            tasks=args.tasks, episodes=args.episodes, first_layout=args.first_layout,
            image_size=args.image_size, max_steps=args.max_steps,
            actions_per_chunk=args.actions_per_chunk, device=args.device, video=args.video,
            workers=args.workers, episodes_per_shard=args.episodes_per_shard,
        )  # fmt: skip
    except ValueError as error:
        parser.error(str(error))
    print(json.dumps(summary["cells"], indent=1))
    print(f"{time.perf_counter() - started:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
