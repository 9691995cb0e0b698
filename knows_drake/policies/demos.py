"""Demonstrations from the scripted expert, saved as a LeRobotDataset.

Obstacle-free LIBERO (as LIBERO's own training data has no obstacles): for each task, either
LIBERO's fixed initial states (`layouts="libero"`: episode e uses init state e, with
SafeLIBERO's protocol env.seed(7)) or fresh layouts from LIBERO's own placement sampler
(`layouts="sampled"`: episode e is env.seed(SAMPLED_LAYOUT_SEED + e) with no init state, so
any number of demonstrations can be recorded without touching the 50 fixed layouts that
evaluation uses), optionally with noise on the executed actions (`--action-noise`, DART);
20 settling steps, at most 300 steps (550 for libero_10); the expert runs on privileged object
poses while both cameras are rendered at the policy's resolution. Only successful episodes are
kept (unless asked otherwise). Frames: `observation.images.image`
(agent view) and `observation.images.wrist_image` (upright, uint8), `observation.state`
(end-effector position, axis-angle, two finger positions: 8), `action` (7), `task` (the LIBERO
instruction), at 20 fps; with `--grounding`, also `observation.grounding`, each object's
projected position in both cameras (knows_drake.policies.grounding; the object lists go into
knows_drake_demos.json). Episodes are written as they finish.

    python -m knows_drake.policies.demos --out data/demos --episodes 20 --image-size 128
    python -m knows_drake.policies.demos --out data/demos --episodes 70 --layouts sampled
    python -m knows_drake.policies.demos --out data/grounded --episodes 20 --grounding
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid, libero_filter_config
from knows_drake.benchmark.init_states import load_init_states
from knows_drake.benchmark.tasks import (
    SAFELIBERO_LEVELS,
    SUITES,
    TASKS_PER_SUITE,
    safelibero_task,
)
from knows_drake.geometry import Ellipsoid
from knows_drake.policies.chunking import proprio_state
from knows_drake.policies.deflection import (
    DEFLECTION_SEED,
    InvisibleObstacleFilter,
    sample_invisible_obstacle,
)
from knows_drake.policies.grounding import (
    DEMOS_RECORD,
    GROUNDING_KEY,
    grounding_feature,
    grounding_labels,
    grounding_objects,
)
from knows_drake.policies.interface import Observation
from knows_drake.policies.scripted_expert import (
    ScriptedExpert,
    UnsupportedTaskError,
    derive_plan,
    fixed_targets_from_scene,
)
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file
from knows_drake.values import AGENTVIEW, WRIST
from knows_drake.workers import run_jobs

logger = logging.getLogger(__name__)

FPS = 20
IMAGE_KEYS = {"agentview": "observation.images.image", "wrist": "observation.images.wrist_image"}


def demo_tasks() -> list[tuple[str, str, str]]:
    """(LIBERO suite, task name, instruction) of every task of the SafeLIBERO benchmark (the 16
    of level I and the goal suite's level II swap), each once."""
    seen = {}
    for suite in SUITES:
        for level in SAFELIBERO_LEVELS:
            for index in range(TASKS_PER_SUITE):
                task = safelibero_task(suite, index, level)
                seen.setdefault(task.name, (task.libero_suite, task.name, task.instruction))
    return list(seen.values())


def features(image_size: int, video: bool = False, grounding: bool = False) -> dict:
    image = {
        "dtype": "video" if video else "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channel"],
    }  # noqa: E501
    return {
        IMAGE_KEYS["agentview"]: image,
        IMAGE_KEYS["wrist"]: dict(image),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        **({GROUNDING_KEY: grounding_feature()} if grounding else {}),
    }


def scene_proprio_state(scene) -> np.ndarray:
    """[p_WE (3), axis-angle of R_WE (3), finger positions (2)] as LIBERO policies read it."""
    return proprio_state(scene.X_WE().matrix(), scene.gripper_qpos())


def scene_observation(scene, instruction: str):
    """What a VLA sees in `scene` now (the same images and state the demonstrations record)."""
    return Observation(
        agentview_rgb=np.array(scene.rgb(AGENTVIEW)),
        wrist_rgb=np.array(scene.rgb(WRIST)),
        state=scene_proprio_state(scene),
        instruction=instruction,
    )


@dataclass
class DemoStats:
    episodes_tried: int = 0
    episodes_kept: int = 0
    frames: int = 0
    per_task: dict = field(default_factory=dict)  # name -> [kept, tried]
    skipped: dict = field(default_factory=dict)  # name -> why the expert cannot do it


_SCENES: dict = {}  # per process: the scene of the task it used last


def task_scene(libero_suite: str, name: str, image_size: int):
    """(scene with both cameras, the task's LIBERO init states) of an obstacle-free task; this
    process's scene of the same task is reused (building one takes seconds)."""
    key = (libero_suite, name, image_size)
    if key not in _SCENES:
        for old in _SCENES.values():
            old[0].close()
        _SCENES.clear()
        scene = LiberoScene(
            task_bddl_file(libero_suite, name), image_size=image_size, cameras=(AGENTVIEW, WRIST)
        )
        _SCENES[key] = (scene, load_init_states(task_init_states_file(libero_suite, name)))
    return _SCENES[key]


def max_steps_for(libero_suite: str) -> int:
    """SafeLIBERO's episode limit: 300 control steps, 550 for the long (libero_10) suite."""
    return 550 if libero_suite == "libero_10" else 300


LAYOUTS = ("libero", "sampled")
# Sampled layouts are seeded far from SafeLIBERO's env.seed(7), so no sampled episode
# reproduces the placement draw of an evaluation episode.
SAMPLED_LAYOUT_SEED = 100_000
NOISE_SEED = 7_000  # with the episode index: the executed-action noise of `action_noise`


def reset_task_scene(scene, init_states, episode: int, layouts: str = "libero") -> None:
    """SafeLIBERO's protocol without obstacles: LIBERO init state `episode`, env.seed(7), 20
    settling steps; or, for `layouts="sampled"`, the layout LIBERO's placement sampler draws
    after env.seed(SAMPLED_LAYOUT_SEED + episode)."""
    if layouts == "libero":
        scene.reset(init_states[episode % len(init_states)], seed=7, settle_steps=20)
    elif layouts == "sampled":
        scene.reset(None, seed=SAMPLED_LAYOUT_SEED + episode, settle_steps=20)
    else:
        raise ValueError(f"layouts must be one of {LAYOUTS}, got {layouts!r}")


def run_until_success(scene, act, max_steps: int) -> tuple[bool, int, float]:
    """Steps `scene` with `act()` (called once per control step, before it) until the task
    succeeds or `max_steps` pass: (success, steps taken, seconds spent in `act`)."""
    seconds = 0.0
    for step in range(1, max_steps + 1):
        tick = time.perf_counter()
        action = act()
        seconds += time.perf_counter() - tick
        scene.step(action)
        if scene.success():
            return True, step, seconds
    return False, max_steps, seconds


def record_episode(
    libero_suite: str,
    name: str,
    instruction: str,
    episode: int,
    image_size: int,
    max_steps,
    layouts: str = "libero",
    action_noise: float = 0.0,
    invisible_obstacle: bool = False,
    grounding: bool = False,
) -> tuple[bool, list[dict]]:
    """One expert episode of a standard LIBERO task: (success, frames).

    With `action_noise` > 0 the arm executes the expert's action plus Gaussian noise of that
    standard deviation on the six arm dimensions (normalised units, seeded by the episode),
    while each frame is labelled with the expert's clean action (DART): the demonstrations then
    show how the expert recovers from the small deviations a learned policy makes.
    With `invisible_obstacle` the executed action also passes a CBF-QP filter that avoids one
    obstacle which is not in the scene (knows_drake.policies.deflection, seeded by the
    episode); labels stay the expert's own actions, so the frames show it carrying on after a
    safety filter has pushed it off its path.
    With `grounding` each frame also carries the objects' projected positions (GROUNDING_KEY,
    taken with the images, before the step)."""
    scene, init_states = task_scene(libero_suite, name, image_size)
    reset_task_scene(scene, init_states, episode, layouts)
    plan = derive_plan(task_bddl_file(libero_suite, name))
    expert = ScriptedExpert.from_scene(plan, scene)
    frames = []
    noise = np.random.default_rng([NOISE_SEED, episode])
    deflect = invisible_obstacle_filter(scene, plan, episode) if invisible_obstacle else None
    objects = grounding_objects(task_bddl_file(libero_suite, name)) if grounding else None

    def act():
        action = expert.act(scene.X_WE(), scene.gripper_qpos(), scene.object_poses())
        observation = scene_observation(scene, instruction)
        frames.append(
            {
                IMAGE_KEYS["agentview"]: observation.agentview_rgb,
                IMAGE_KEYS["wrist"]: observation.wrist_rgb,
                "observation.state": observation.state,
                "action": np.asarray(action, dtype=np.float32),
                "task": instruction,
                **({GROUNDING_KEY: grounding_labels(scene, objects)} if grounding else {}),
            }
        )
        if action_noise > 0.0:
            action = np.array(action, dtype=float)
            action[:6] = np.clip(action[:6] + noise.normal(0.0, action_noise, 6), -1.0, 1.0)
        if deflect is not None:
            X_WE = scene.X_WE()
            action = deflect(action, X_WE.translation, X_WE.rotation)
        return action

    success, steps, _ = run_until_success(scene, act, max_steps or max_steps_for(libero_suite))
    if deflect is not None:
        logger.info(
            "%s episode %d: invisible obstacle %s deflected %d of %d steps (%d stops), %s",
            name, episode, deflect.obstacle.ellipsoid, deflect.deflected_steps, steps,
            deflect.emergency_stops, "success" if success else "failure",
        )  # fmt: skip
    return success, frames


def invisible_obstacle_filter(scene, plan, episode: int):
    """The InvisibleObstacleFilter of `episode` in a freshly reset `scene` (its first
    pick-and-place step's object and destination), or None if no obstacle keeps clear."""
    step = plan.steps[0]
    target = ground_truth_ellipsoid(scene, step.object_name)
    if step.destination.kind == "fixture_region":
        p_W = fixed_targets_from_scene(plan, scene)[step.destination.name].p_W
        destination = Ellipsoid(np.array(p_W), np.eye(3), np.array([0.05, 0.05, 0.02]))
    else:
        destination = ground_truth_ellipsoid(scene, step.destination.anchor)
    config = libero_filter_config()
    X_WE = scene.X_WE()

    def start_barrier(obstacle):
        return InvisibleObstacleFilter(obstacle, config).barrier(X_WE.translation, X_WE.rotation)

    obstacle = sample_invisible_obstacle(
        np.random.default_rng([DEFLECTION_SEED, episode]),
        p_WE_start=np.asarray(X_WE.translation),
        target=target,
        destination=destination,
        table_z=float(scene.geometry_points(step.object_name)[:, 2].min()),
        start_barrier=start_barrier,
    )
    if obstacle is None:
        logger.warning("episode %d: no invisible obstacle keeps clear of the task", episode)
        return None
    return InvisibleObstacleFilter(obstacle, config)


def record_demonstrations(
    root,
    *,
    tasks=None,
    episodes: int = 20,
    first_episode: int = 0,
    image_size: int = 128,
    max_steps: int | None = None,
    keep_failures: bool = False,
    layouts: str = "libero",
    action_noise: float = 0.0,
    invisible_obstacle: bool = False,
    video: bool = False,
    grounding: bool = False,
    workers: int = 1,
    episodes_per_shard: int = 5,
    repo_id: str = "knows-drake/expert-demos",
    progress: bool = True,
) -> DemoStats:
    """Records `episodes` expert episodes per task into a new LeRobotDataset at `root`.

    The work is cut into shards (one task, at most `episodes_per_shard` episodes); each shard is
    rendered *and written* as its own LeRobotDataset by one process (writing costs about as much
    as rendering, so it must run in parallel too), then lerobot's `aggregate_datasets` joins the
    shards in task and episode order: the dataset does not depend on `workers` or on timing.
    `invisible_obstacle` deflects the expert round one obstacle that only a CBF filter sees
    (record_episode). `video` stores the images as AV1 videos (lerobot's encoder) instead of
    PNGs, 12-13 times smaller at 128 px (lossy): for a dataset that must travel, e.g. to a GPU
    host. `grounding` adds each object's projected position to every frame (GROUNDING_KEY) and
    the tasks' object lists (instruction -> names, queries, roles) to knows_drake_demos.json.
    Finished shards are kept in `<root>.shards` until the end, so a killed run that is started
    again with the same arguments records only the shards it had not finished.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.aggregate import aggregate_datasets  # lazy: lerobot imports torch

    if layouts not in LAYOUTS:
        raise ValueError(f"layouts must be one of {LAYOUTS}, got {layouts!r}")
    if not 0.0 <= action_noise <= 1.0:
        raise ValueError(f"action_noise must be in [0, 1] (normalised units), got {action_noise}")
    if first_episode < 0:
        raise ValueError(f"first_episode must be >= 0, got {first_episode}")
    tasks = demo_tasks() if tasks is None else list(tasks)
    root = Path(root)
    shards_root = root.with_name(root.name + ".shards")
    if root.exists():
        if (root / "knows_drake_demos.json").exists() or not shards_root.is_dir():
            raise ValueError(f"{root} exists: give a new folder for the dataset")
        shutil.rmtree(root)  # an aggregation cut short: its shards are all still there
    stats = DemoStats()
    jobs = []
    grounded = {}  # instruction -> the objects its grounding labels are about
    for libero_suite, name, instruction in tasks:
        try:
            derive_plan(task_bddl_file(libero_suite, name))
        except UnsupportedTaskError as error:  # e.g. opening a drawer: not pick-and-place
            logger.warning("no demonstrations for %s: %s", name, error)
            stats.per_task[name] = [0, 0]
            stats.skipped[name] = str(error)
            continue
        stats.per_task[name] = [0, episodes]
        if grounding:
            objects = grounding_objects(task_bddl_file(libero_suite, name)).to_json()
            if grounded.setdefault(instruction, objects) != objects:
                raise ValueError(f"two tasks say {instruction!r} about different objects")
        for first in range(0, episodes, episodes_per_shard):
            shard = shards_root / f"{len(jobs):04d}"
            episode_range = range(
                first_episode + first, first_episode + min(episodes, first + episodes_per_shard)
            )
            jobs.append(
                _ShardJob(
                    shard, repo_id, libero_suite, name, instruction, tuple(episode_range),
                    image_size, max_steps, keep_failures, layouts, action_noise, video,
                    invisible_obstacle, grounding,
                )
            )  # fmt: skip
    bar = tqdm(total=len(jobs), unit="shard", disable=not progress)
    results = {job.shard: _finished_shard(job) for job in jobs}
    results = {shard: result for shard, result in results.items() if result is not None}
    # Longest episodes first (libero_10 runs up to 550 steps), so no worker finishes alone.
    todo = sorted(
        (job for job in jobs if job.shard not in results),
        key=lambda job: -max_steps_for(job.libero_suite),
    )
    bar.update(len(jobs) - len(todo))

    def finished(job, result) -> None:
        results[job.shard] = result
        bar.update()

    run_jobs(record_shard, todo, workers=workers, on_result=finished)
    bar.close()
    kept_shards = []
    for job in jobs:
        kept, frames = results[job.shard]
        stats.episodes_tried += len(job.episodes)
        stats.episodes_kept += kept
        stats.frames += frames
        stats.per_task[job.name][0] += kept
        if kept:
            kept_shards.append(job.shard)
    if not kept_shards:
        raise ValueError("no episode was kept: nothing to write")
    aggregate_datasets([repo_id] * len(kept_shards), repo_id, roots=kept_shards, aggr_root=root)
    shutil.rmtree(shards_root, ignore_errors=True)
    (root / DEMOS_RECORD).write_text(
        json.dumps(
            {
                **stats.__dict__,
                "image_size": image_size,
                "layouts": layouts,
                "action_noise": action_noise,
                "invisible_obstacle": invisible_obstacle,
                "video": video,
                **({"grounding": grounded} if grounding else {}),
                "fingerprint": fingerprint(root),
            }
        )
    )
    return stats


@dataclass(frozen=True)
class _ShardJob:
    shard: Path
    repo_id: str
    libero_suite: str
    name: str
    instruction: str
    episodes: tuple[int, ...]
    image_size: int
    max_steps: int | None
    keep_failures: bool
    layouts: str = "libero"
    action_noise: float = 0.0
    video: bool = False
    invisible_obstacle: bool = False
    grounding: bool = False


_SHARD_DONE = "knows_drake_shard.json"


def _finished_shard(job: _ShardJob) -> tuple[int, int] | None:
    """(kept, frames) of a shard an earlier run finished with the same job, else None."""
    marker = job.shard / _SHARD_DONE
    if not marker.is_file():
        return None
    record = json.loads(marker.read_text())
    if record["job"] != _job_key(job):
        return None
    return record["kept"], record["frames"]


def _job_key(job: _ShardJob) -> list:
    return [job.libero_suite, job.name, list(job.episodes), job.image_size, job.max_steps,
            job.keep_failures, job.layouts, job.action_noise, job.video,
            *([True] if job.invisible_obstacle else []),
            *(["grounding"] if job.grounding else [])]  # fmt: skip


def record_shard(job: _ShardJob) -> tuple[int, int]:
    """Renders and writes one shard's episodes as a LeRobotDataset: (episodes kept, frames)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # lazy: lerobot imports torch

    shutil.rmtree(job.shard, ignore_errors=True)  # unfinished, or from another job
    dataset = None
    kept = frames_written = 0
    for episode in job.episodes:
        success, frames = record_episode(
            job.libero_suite, job.name, job.instruction, episode, job.image_size, job.max_steps,
            job.layouts, job.action_noise, job.invisible_obstacle, job.grounding,
        )  # fmt: skip
        if not (success or job.keep_failures):
            continue
        if dataset is None:
            dataset = LeRobotDataset.create(
                job.repo_id, fps=FPS, features=features(job.image_size, job.video, job.grounding),
                root=job.shard, use_videos=job.video, robot_type="panda", image_writer_threads=4,
            )  # fmt: skip
        for frame in frames:
            dataset.add_frame(frame)
        dataset.save_episode()
        kept, frames_written = kept + 1, frames_written + len(frames)
    if dataset is not None:
        dataset.finalize()
    job.shard.mkdir(parents=True, exist_ok=True)
    (job.shard / _SHARD_DONE).write_text(
        json.dumps({"job": _job_key(job), "kept": kept, "frames": frames_written})
    )
    return kept, frames_written


def fingerprint(root) -> str:
    """sha256 over the dataset's data and metadata files (names and bytes), images and the
    recorders' own reports (knows_drake_*) excluded."""
    digest = hashlib.sha256()
    root = Path(root)
    for path in sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix in (".parquet", ".json", ".jsonl")
    ):
        if path.name.startswith("knows_drake_"):
            continue
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the dataset")
    parser.add_argument("--episodes", type=int, default=20, help="per task")
    parser.add_argument(
        "--first-episode", type=int, default=0,
        help="index of the first episode (its layout: init state or sampler seed), e.g. to add "
        "layouts to an earlier recording",
    )  # fmt: skip
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--task", action="append", help="LIBERO task name(s); default: all")
    parser.add_argument(
        "--layouts",
        choices=LAYOUTS,
        default="libero",
        help="libero: LIBERO's fixed init states 0..N-1; sampled: fresh layouts from LIBERO's "
        "placement sampler (none of the fixed 50 that evaluation uses)",
    )
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="std of Gaussian noise added to the executed arm actions (labels stay clean)",
    )
    parser.add_argument(
        "--invisible-obstacle",
        action="store_true",
        help="deflect the expert through a CBF filter round one obstacle that is not in the "
        "scene (labels stay the expert's actions)",
    )
    parser.add_argument(
        "--video",
        action="store_true",
        help="store the images as AV1 videos (12-13x smaller, lossy) instead of PNGs",
    )
    parser.add_argument(
        "--grounding",
        action="store_true",
        help="also record each object's projected position in both cameras "
        "(observation.grounding), for grounding co-training",
    )
    parser.add_argument("--workers", type=int, default=1, help="spawned rendering processes")
    args = parser.parse_args(argv)
    tasks = demo_tasks()
    if args.task:
        unknown = set(args.task) - {name for _, name, _ in tasks}
        if unknown:
            parser.error(f"unknown task(s) {sorted(unknown)}")
        tasks = [t for t in tasks if t[1] in args.task]
    start = time.perf_counter()
    stats = record_demonstrations(
        args.out,
        tasks=tasks,
        episodes=args.episodes,
        first_episode=args.first_episode,
        image_size=args.image_size,
        layouts=args.layouts,
        action_noise=args.action_noise,
        invisible_obstacle=args.invisible_obstacle,
        video=args.video,
        grounding=args.grounding,
        workers=args.workers,
    )
    print(
        f"{stats.episodes_kept}/{stats.episodes_tried} episodes kept, {stats.frames} frames, "
        f"{len(stats.per_task)} tasks, {time.perf_counter() - start:.0f} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
