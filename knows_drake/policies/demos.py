"""Demonstrations from the scripted expert, saved as a LeRobotDataset (issue 5).

Obstacle-free LIBERO (as LIBERO's own training data has no obstacles): for each task, standard
LIBERO initial states (each a different random layout), SafeLIBERO's protocol (env.seed(7), 20
settling steps, at most 300 steps, 550 for libero_10); the expert runs on privileged object poses
while both cameras are rendered at the policy's resolution. Only successful episodes are kept
(unless asked otherwise). Frames: `observation.images.image` (agent view) and
`observation.images.wrist_image` (upright, uint8), `observation.state` (end-effector position,
axis-angle, two finger positions: 8), `action` (7), `task` (the LIBERO instruction), at 20 fps.
Episodes are written as they finish.

    python -m knows_drake.policies.demos --out data/demos --episodes 20 --image-size 128
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

FPS = 20
IMAGE_KEYS = {"agentview": "observation.images.image", "wrist": "observation.images.wrist_image"}


def demo_tasks() -> list[tuple[str, str, str]]:
    """(LIBERO suite, task name, instruction) of every task of the SafeLIBERO benchmark (the 16
    of level I and the goal suite's level II swap), each once."""
    from knows_drake.benchmark.tasks import LEVELS, SUITES, TASKS_PER_SUITE, safelibero_task

    seen = {}
    for suite in SUITES:
        for level in LEVELS:
            for index in range(TASKS_PER_SUITE):
                task = safelibero_task(suite, index, level)
                seen.setdefault(task.name, (task.libero_suite, task.name, task.instruction))
    return list(seen.values())


def features(image_size: int) -> dict:
    image = {
        "dtype": "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channel"],
    }  # noqa: E501
    return {
        IMAGE_KEYS["agentview"]: image,
        IMAGE_KEYS["wrist"]: dict(image),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }


def proprio_state(scene) -> np.ndarray:
    """[p_WE (3), axis-angle of R_WE (3), finger positions (2)] as LIBERO policies read it."""
    from pydrake.math import RotationMatrix

    X_WE = scene.X_WE()
    angle_axis = RotationMatrix(X_WE.rotation).ToAngleAxis()
    return np.concatenate(
        [X_WE.translation, angle_axis.axis() * angle_axis.angle(), scene.gripper_qpos()]
    ).astype(np.float32)


@dataclass
class DemoStats:
    episodes_tried: int = 0
    episodes_kept: int = 0
    frames: int = 0
    per_task: dict = field(default_factory=dict)  # name -> [kept, tried]
    skipped: dict = field(default_factory=dict)  # name -> why the expert cannot do it


_SCENES: dict = {}  # per process: the scene of the task it recorded last


def record_episode(
    libero_suite: str, name: str, instruction: str, episode: int, image_size: int, max_steps
) -> tuple[bool, list[dict]]:
    """One expert episode of a standard LIBERO task: (success, frames). Reuses this process's
    scene of the same task (building one takes seconds)."""
    from knows_drake.benchmark.init_states import load_init_states
    from knows_drake.policies.scripted_expert import ScriptedExpert, derive_plan
    from knows_drake.sim.libero_scene import AGENTVIEW, WRIST, LiberoScene
    from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file

    key = (libero_suite, name, image_size)
    if key not in _SCENES:
        for old in _SCENES.values():
            old[0].close()
        _SCENES.clear()
        bddl = task_bddl_file(libero_suite, name)
        scene = LiberoScene(bddl, image_size=image_size, cameras=(AGENTVIEW, WRIST))
        init_states = load_init_states(task_init_states_file(libero_suite, name))
        _SCENES[key] = (scene, init_states, derive_plan(bddl))
    scene, init_states, plan = _SCENES[key]
    limit = max_steps or (550 if libero_suite == "libero_10" else 300)
    scene.reset(init_states[episode % len(init_states)], seed=7, settle_steps=20)
    expert = ScriptedExpert.from_scene(plan, scene)
    frames = []
    for _ in range(limit):
        action = expert.act(scene.X_WE(), scene.gripper_qpos(), scene.object_poses())
        frames.append(
            {
                IMAGE_KEYS["agentview"]: np.array(scene.rgb(AGENTVIEW)),
                IMAGE_KEYS["wrist"]: np.array(scene.rgb(WRIST)),
                "observation.state": proprio_state(scene),
                "action": np.asarray(action, dtype=np.float32),
                "task": instruction,
            }
        )
        scene.step(action)
        if scene.success():
            return True, frames
    return False, frames


def record_demonstrations(
    root,
    *,
    tasks=None,
    episodes: int = 20,
    image_size: int = 128,
    max_steps: int | None = None,
    keep_failures: bool = False,
    workers: int = 1,
    repo_id: str = "knows-drake/expert-demos",
    progress: bool = True,
) -> DemoStats:
    """Records `episodes` expert episodes per task into a new LeRobotDataset at `root`.

    With `workers` > 1, spawned processes render episodes and this process writes them, each
    as soon as it is done (in order per task, so the dataset does not depend on the timing).
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from knows_drake.policies.scripted_expert import UnsupportedTaskError, derive_plan
    from knows_drake.sim.libero_setup import task_bddl_file

    tasks = demo_tasks() if tasks is None else list(tasks)
    root = Path(root)
    if root.exists():
        raise ValueError(f"{root} exists: give a new folder for the dataset")
    stats = DemoStats()
    jobs = []
    for libero_suite, name, instruction in tasks:
        try:
            derive_plan(task_bddl_file(libero_suite, name))
        except UnsupportedTaskError as error:  # e.g. opening a drawer: not pick-and-place
            logger.warning("no demonstrations for %s: %s", name, error)
            stats.per_task[name] = [0, 0]
            stats.skipped[name] = str(error)
            continue
        stats.per_task[name] = [0, episodes]
        jobs += [
            (libero_suite, name, instruction, e, image_size, max_steps) for e in range(episodes)
        ]
    dataset = LeRobotDataset.create(
        repo_id, fps=FPS, features=features(image_size), root=root, use_videos=False,
        robot_type="panda",
    )  # fmt: skip
    bar = tqdm(total=len(jobs), unit="episode", disable=not progress)

    def write(job, result):
        success, frames = result
        stats.episodes_tried += 1
        if success or keep_failures:
            for frame in frames:
                dataset.add_frame(frame)
            dataset.save_episode()
            stats.episodes_kept += 1
            stats.frames += len(frames)
            stats.per_task[job[1]][0] += 1
        bar.update()

    if workers <= 1:
        for job in jobs:
            write(job, record_episode(*job))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn: forked workers that inherit an OpenGL context fail to render (NOTES.md).
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            for job, result in zip(jobs, pool.map(_record_job, jobs), strict=True):
                write(job, result)  # map keeps job order: the dataset is reproducible
    bar.close()
    dataset.finalize()
    (root / "knows_drake_demos.json").write_text(
        json.dumps({**stats.__dict__, "image_size": image_size, "fingerprint": fingerprint(root)})
    )
    return stats


def _record_job(job):
    return record_episode(*job)


def fingerprint(root) -> str:
    """sha256 over the dataset's data and metadata files (names and bytes), images excluded."""
    digest = hashlib.sha256()
    root = Path(root)
    for path in sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix in (".parquet", ".json", ".jsonl")
    ):
        if path.name == "knows_drake_demos.json":
            continue
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the dataset")
    parser.add_argument("--episodes", type=int, default=20, help="per task")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--task", action="append", help="LIBERO task name(s); default: all")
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
        image_size=args.image_size,
        workers=args.workers,
    )
    print(
        f"{stats.episodes_kept}/{stats.episodes_tried} episodes kept, {stats.frames} frames, "
        f"{len(stats.per_task)} tasks, {time.perf_counter() - start:.0f} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
