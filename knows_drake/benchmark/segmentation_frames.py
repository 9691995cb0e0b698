"""Training frames for the learned segmenter: both cameras on sampled layouts, simulator masks.

Layouts are disjoint from evaluation (LIBERO's init states 0..49 with env.seed(7)): LIBERO's own
placement sampler draws every standard object after env.seed(SEGMENTATION_LAYOUT_SEED + n), as
the sampled demonstrations do (knows_drake.policies.demos), with seeds of their own. The active
obstacle is then placed the way the benchmark's layout spec places it at the shard's level (I:
beside the target, II: on the way, on the pedestal where the task has one), with more jitter and
a random yaw; some layouts put it anywhere on the table, some leave every obstacle parked.
Distractors under its footprint are pushed clear; then the 20 settling steps. The arm then moves
towards a random point above a random object (privileged poses: this is data generation), and
both cameras are rendered at the settled start and at a few steps of that motion.

Each shard holds `layouts_per_shard` layouts of one task and level: `rgb` (N, H, W, 3) uint8,
`labels` (N, H, W) int16 (index into the shard's `names`, -1: no movable object), `depth`
(N, H, W) float16 metric z-depth (+inf: nothing seen; for an RGB-D variant), `camera`,
`layout` and `step` per frame, and a JSON `meta` (task, names, BDDL categories, image size).
Shards are written atomically and skipped when present, so a re-run resumes.

    python -m knows_drake.benchmark.segmentation_frames --out data/segmentation \\
        --tasks spatial:0,object:0 --layouts 40 --workers 1
    python -m knows_drake.benchmark.segmentation_frames --out data/segmentation \\
        --layouts 400 --workers 16
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from knows_drake.benchmark.bddl import parse_bddl
from knows_drake.benchmark.layouts import layout_spec, obstacle_rotation, push_clear
from knows_drake.benchmark.obstacles import (
    collision_shape,
    obstacle_model,
    pedestal_model,
    suite_obstacle_models,
)
from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
from knows_drake.benchmark.tasks import (
    SAFELIBERO_LEVELS,
    SETTLE_ACTION,
    SETTLE_STEPS,
    SUITES,
    TASKS_PER_SUITE,
)
from knows_drake.values import CAMERA_NAMES
from knows_drake.workers import run_jobs

logger = logging.getLogger(__name__)

SEGMENTATION_LAYOUT_SEED = 200_000
"""Far from SafeLIBERO's env.seed(7) and the sampled demonstrations' 100_000 + e."""
_SEEDS_PER_TASK = 10_000
FIRST_OBJECT_INSTANCE = 4  # LiberoScene: background, arena, robot, gripper, then the objects
STYLES = ("level", "anywhere", "none")
STYLE_P = (0.75, 0.15, 0.10)


@dataclass(frozen=True)
class ShardJob:
    out: str
    suite: str
    task_index: int
    level: str
    shard: int
    layouts_per_shard: int
    image_size: int
    snapshots: int  # frames per camera after the settled start, along the arm's motion
    motion_steps: int

    @property
    def path(self) -> Path:
        return Path(self.out) / f"{self.suite}-{self.task_index}-{self.level}-{self.shard:04d}.npz"

    @property
    def first_layout(self) -> int:
        return self.shard * self.layouts_per_shard


def task_slot(suite: str, task_index: int, level: str) -> int:
    return (SUITES.index(suite) * TASKS_PER_SUITE + task_index) * 2 + SAFELIBERO_LEVELS.index(level)


def layout_seed(suite: str, task_index: int, level: str, layout: int) -> int:
    if not 0 <= layout < _SEEDS_PER_TASK:
        raise ValueError(f"layout index {layout} outside [0, {_SEEDS_PER_TASK})")
    return SEGMENTATION_LAYOUT_SEED + _SEEDS_PER_TASK * task_slot(suite, task_index, level) + layout


def parse_tasks(text: str | None) -> list[tuple[str, int]]:
    """'spatial:0,object:1' -> pairs; None or 'all': every SafeLIBERO task."""
    if not text or text == "all":
        return [(suite, index) for suite in SUITES for index in range(TASKS_PER_SUITE)]
    pairs = []
    for item in text.split(","):
        suite, index = item.split(":")
        if suite not in SUITES or not 0 <= int(index) < TASKS_PER_SUITE:
            raise ValueError(f"unknown task {item!r}: give suite:index, suites {SUITES}")
        pairs.append((suite, int(index)))
    return pairs


def _disc_overlaps(lo, hi, centre, radius, clearance) -> bool:
    return bool(push_clear(lo, hi, centre, radius, clearance).any())


class LayoutSampler:
    """Sampled training layouts of one task file (see the module docstring)."""

    def __init__(self, scene, template, level: str):
        self.scene = scene
        self.template = template
        self.level = level
        self.spec = layout_spec()
        task_layout = self.spec.task(template.suite, template.task_index)
        self.level_layout = task_layout.levels[level]
        self.pedestal = (
            None if task_layout.pedestal is None else pedestal_model(task_layout.pedestal)
        )
        self.models = {m.obstacle_type: m for m in suite_obstacle_models(template.suite)}
        problem = parse_bddl(template.bddl_file)
        self.categories = {o.name: o.category for o in problem.objects}
        self.scene_spec = self.spec.scenes[problem.problem_name.lower()]
        self.distractors = [
            name
            for name in scene.movable_object_names
            if name not in template.obstacle_names
            and name != template.pedestal
            and name != (self.pedestal.instance_name if self.pedestal else None)
        ]

    def reset(self, seed: int, rng: np.random.Generator) -> dict:
        """Starts a sampled layout (settled); returns what was chosen."""
        scene = self.scene
        scene.reset(None, seed=seed, settle_steps=0)
        style = str(rng.choice(STYLES, p=STYLE_P))
        chosen = dict(seed=seed, style=style, obstacle=None)
        if style != "none":
            for _ in range(20):
                placement = self._draw(style, rng)
                if placement is not None:
                    self._place(*placement)
                    chosen.update(
                        obstacle=placement[0].instance_name, on_pedestal=bool(placement[4])
                    )
                    break
            else:
                chosen["style"] = "none"
        for _ in range(SETTLE_STEPS):
            scene.step(SETTLE_ACTION)
        return chosen

    def _draw(self, style: str, rng):
        """(model, xy, rotation, footprint (lo, hi), on pedestal) or None if it hits the target."""
        scene, spec = self.scene, self.spec
        target = self.template.target_object
        target_xy = np.asarray(scene.object_pose(target).translation[:2])
        level_layout = self.level_layout
        if style == "level":
            obstacle_type = str(rng.choice(level_layout.types))
            placement = level_layout.placements[obstacle_type]
            nominal = np.asarray(placement.xy, dtype=float)
            if placement.anchor == "target":
                nominal = nominal + target_xy
            radius, angle = 0.05 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            xy = nominal + radius * np.array([math.cos(angle), math.sin(angle)])
            yaw = math.radians(placement.yaw_deg) + rng.uniform(-0.5, 0.5)
            on_pedestal = level_layout.on_pedestal and self.pedestal is not None
        else:
            obstacle_type = str(rng.choice(list(self.models)))
            xmin, ymin, xmax, ymax = self.scene_spec.bounds
            xy = rng.uniform((xmin + 0.05, ymin + 0.05), (xmax - 0.05, ymax - 0.05))
            yaw = rng.uniform(-math.pi, math.pi)
            on_pedestal = self.pedestal is not None and rng.uniform() < 0.3
        model = self.models.get(obstacle_type) or obstacle_model(obstacle_type)
        rotation = obstacle_rotation(obstacle_type, yaw)
        corners = collision_shape(model).posed(rotation)[:, :2]
        lo, hi = corners.min(axis=0) + xy, corners.max(axis=0) + xy
        if on_pedestal:
            half = np.asarray(self.pedestal.half_extents[:2])
            lo, hi = np.minimum(lo, xy - half), np.maximum(hi, xy + half)
        radius = spec.object_radii.get(self.categories.get(target, ""), 0.05)
        if _disc_overlaps(lo, hi, target_xy, radius, 0.01):
            return None
        return model, xy, rotation, (lo, hi), on_pedestal

    def _place(self, model, xy, rotation, footprint, on_pedestal):
        from knows_drake.values import Pose

        scene, spec = self.scene, self.spec
        clearance = spec.settle_clearance_m
        lo, hi = footprint
        for name in self.distractors:
            if name == self.template.target_object:
                continue
            pose = scene.object_pose(name)
            radius = spec.object_radii.get(self.categories.get(name, ""), 0.05)
            push = push_clear(lo, hi, pose.translation[:2], radius, spec.motion.clearance_m)
            if push.any():
                moved = pose.translation + np.array([*push, 0.0])
                scene.set_object_pose(name, Pose(moved, pose.rotation))
        support_z = self.scene_spec.surface_z + clearance
        if on_pedestal:
            pedestal = self.pedestal.instance_name
            scene.set_object_pose(pedestal, Pose(np.array([*xy, support_z]), np.eye(3)))
            support_z += self.pedestal.height + clearance
        bottom = collision_shape(model).bottom_below_origin(rotation)
        scene.set_object_pose(
            model.instance_name, Pose(np.array([*xy, support_z + bottom]), rotation)
        )


def _arm_motion(scene, names, rng, steps: int, snapshot_steps: set[int], record):
    """Moves the gripper towards a random point above a random object, recording at
    `snapshot_steps` (0: before moving)."""
    if 0 in snapshot_steps:
        record(0)
    poses = scene.object_poses()
    visible = [n for n in names if np.linalg.norm(poses[n].translation[:2]) < 2.0]
    goal_object = str(rng.choice(visible)) if visible else None
    gripper = -1.0
    speed = rng.uniform(0.4, 1.0)
    for step in range(1, steps + 1):
        if goal_object is None:
            break
        if step == 1 or rng.uniform() < 0.05:
            above = scene.object_pose(goal_object).translation
            goal = above + np.array([*rng.uniform(-0.06, 0.06, 2), rng.uniform(0.03, 0.25)])
        if rng.uniform() < 0.03:
            gripper = -gripper
        p = scene.X_WE().translation
        move = np.clip((goal - p) / 0.05 * 0.5, -1.0, 1.0) * speed
        scene.step(np.array([*move, 0.0, 0.0, 0.0, gripper]))
        if step in snapshot_steps:
            record(step)


def render_shard(job: ShardJob) -> dict:
    """Renders one shard (see the module docstring); returns its summary."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if job.path.exists():
        return dict(path=str(job.path), skipped=True)
    start = time.perf_counter()
    template = episode_scenarios(job.suite, job.task_index, job.level, [0])[0]
    scene = make_scene(template, image_size=job.image_size, cameras=CAMERA_NAMES)
    try:
        sampler = LayoutSampler(scene, template, job.level)
        names = scene.movable_object_names
        rgb, depth, labels, cameras, layouts, steps, chosen_all = [], [], [], [], [], [], []
        for layout in range(job.first_layout, job.first_layout + job.layouts_per_shard):
            seed = layout_seed(job.suite, job.task_index, job.level, layout)
            rng = np.random.default_rng([seed, 1])
            chosen = sampler.reset(seed, rng)
            chosen_all.append(chosen)
            later = rng.choice(np.arange(4, job.motion_steps + 1), job.snapshots, replace=False)
            snapshot_steps = {0, *(int(s) for s in later)}

            def record(step, layout=layout):
                for index, camera in enumerate(CAMERA_NAMES):
                    ids = np.asarray(scene.segmentation(camera))
                    local = ids.astype(np.int32) - FIRST_OBJECT_INSTANCE
                    local[(local < 0) | (local >= len(names))] = -1
                    rgb.append(np.asarray(scene.rgb(camera)))
                    depth.append(np.asarray(scene.depth(camera)).astype(np.float16))
                    labels.append(local.astype(np.int16))
                    cameras.append(index)
                    layouts.append(layout)
                    steps.append(step)

            _arm_motion(scene, sampler.distractors, rng, job.motion_steps, snapshot_steps, record)
        meta = dict(
            suite=job.suite,
            task_index=job.task_index,
            level=job.level,
            task_name=template.task_name,
            bddl=template.bddl_file.name,
            names=list(names),
            categories=[sampler.categories[n] for n in names],
            cameras=list(CAMERA_NAMES),
            image_size=job.image_size,
            layouts=chosen_all,
            seed_base=SEGMENTATION_LAYOUT_SEED,
        )
    finally:
        scene.close()
    job.path.parent.mkdir(parents=True, exist_ok=True)
    partial = job.path.with_suffix(".partial.npz")
    np.savez_compressed(
        partial,
        rgb=np.stack(rgb),
        labels=np.stack(labels),
        depth=np.stack(depth),
        camera=np.asarray(cameras, dtype=np.uint8),
        layout=np.asarray(layouts, dtype=np.int32),
        step=np.asarray(steps, dtype=np.int16),
        meta=np.array(json.dumps(meta)),
    )
    os.replace(partial, job.path)
    return dict(path=str(job.path), frames=len(rgb), seconds=time.perf_counter() - start)


def read_shard(path: str | Path) -> dict:
    """A shard's arrays and its meta (a dict)."""
    with np.load(path) as data:
        shard = {key: data[key] for key in data.files if key != "meta"}
        shard["meta"] = json.loads(str(data["meta"]))
    return shard


def shard_jobs(args) -> list[ShardJob]:
    levels = [level.strip() for level in args.levels.split(",") if level.strip()]
    jobs = []
    per_level = math.ceil(args.layouts / len(levels))
    shards = math.ceil(per_level / args.layouts_per_shard)
    for suite, index in parse_tasks(args.tasks):
        for level in levels:
            for shard in range(shards):
                jobs.append(
                    ShardJob(
                        str(args.out),
                        suite,
                        index,
                        level,
                        shard,
                        args.layouts_per_shard,
                        args.image_size,
                        args.snapshots,
                        args.motion_steps,
                    )  # fmt: skip
                )
    return jobs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("data/segmentation"))
    parser.add_argument("--tasks", default="all", help="suite:index list, or all (16 tasks)")
    parser.add_argument("--levels", default="I,II", help="placement rules the layouts follow")
    parser.add_argument("--layouts", type=int, default=40, help="per task, over the levels")
    parser.add_argument("--layouts-per-shard", type=int, default=10)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--snapshots", type=int, default=3, help="frames along the arm motion")
    parser.add_argument("--motion-steps", type=int, default=40)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    jobs = [job for job in shard_jobs(args) if not job.path.exists()]
    logger.info("%d shards to render into %s", len(jobs), args.out)

    def finished(job, result):
        logger.info("%s: %s frames in %.0f s", job.path.name, result.get("frames"),
                    result.get("seconds", 0.0))  # fmt: skip

    run_jobs(render_shard, jobs, workers=args.workers, on_result=finished)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
