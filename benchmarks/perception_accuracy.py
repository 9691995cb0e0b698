"""Perception accuracy against simulator ground truth.

For each scene the EllipsoidTracker (simulator segmentation, agent-view + wrist depth) is
compared with the truth:
- at t = 0, every object it fits: centroid error (fitted centre vs the centre of the minimum-
  volume ellipsoid of the object's collision geometry), the fraction of the collision-geometry
  vertices inside the fitted ellipsoid, and its volume over the geometry's world bounding box;
- while objects move (Level III episodes, the scripted expert driving through the tracked_oracle
  filter): per step, the tracked centre of the moving obstacle and of the carried target (once
  lifted 2 cm) against the ground-truth centre moved rigidly with the object; and how often
  those tracks were frozen.

One JSON line per scene goes to --results as soon as it is measured (a re-run resumes); the
tables are printed at the end.

    python benchmarks/perception_accuracy.py --results results/perception_accuracy.jsonl
    python benchmarks/perception_accuracy.py --static-levels I --moving-tasks spatial:0 \\
        --image-size 128
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

SUITES = ("spatial", "object", "goal", "long")
LIFT_HEIGHT = 0.02  # m above its start: the target counts as carried


def _tracks(diagram, context):
    return diagram.GetOutputPort("tracked_objects").Eval(context)


def _oracle_runner(scenario, policy: str, image_size: int):
    """The run command's (cached) tracked_oracle episode runner for this scenario's scene."""
    from knows_drake import evaluation

    options = evaluation.EvaluationOptions(
        suite=scenario.suite,
        task=scenario.task_index,
        level=scenario.level,
        methods=("tracked_oracle",),
        policy=policy,
        image_size=image_size,
    )
    return evaluation.episode_runner("tracked_oracle", scenario, options)


def static_scene(scenario, image_size: int) -> dict:
    """t = 0 accuracy of every fitted object in one scenario."""
    from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid
    from knows_drake.benchmark.scenarios import reset_scene

    runner = _oracle_runner(scenario, "idle", image_size)
    scene, diagram = runner.scene, runner.diagram
    context = runner.simulator.get_mutable_context()
    diagram.SetDefaultContext(context)
    reset_scene(scene, scenario)
    runner.scene_system.AdoptScene(context)
    start = time.perf_counter()
    tracks = _tracks(diagram, context)
    fit_s = time.perf_counter() - start
    objects = []
    for track in tracks:
        if track.ellipsoid is None:
            continue
        points = scene.geometry_points(track.label)
        truth = ground_truth_ellipsoid(scene, track.label)
        box = np.prod(np.ptp(points, axis=0))
        objects.append(
            dict(
                label=track.label,
                centroid_error_m=float(np.linalg.norm(track.center - truth.center)),
                enclosed=float(track.ellipsoid.contains(points).mean()),
                volume_over_box=float(track.ellipsoid.volume / box),
                volume_over_truth=float(track.ellipsoid.volume / truth.volume),
                provisional=bool(track.provisional),
            )
        )
    unfitted = [(t.label, t.status.value) for t in tracks if t.ellipsoid is None]
    return dict(kind="static", key=scenario.key, fit_s=fit_s, objects=objects, unfitted=unfitted)


def moving_episode(scenario, image_size: int) -> dict:
    """Per-step tracking error of the moving obstacle and of the carried target."""
    from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid

    runner = _oracle_runner(scenario, "expert", image_size)
    followed = {"obstacle": scenario.active_obstacle, "carried": scenario.target_object}
    start_truth = {}
    errors = {role: [] for role in followed}
    frozen = {role: 0 for role in followed}

    def truth_now(scene, name):
        c0, p0, R0 = start_truth[name]
        pose = scene.object_pose(name)
        return pose.rotation @ R0.T @ (c0 - p0) + pose.translation

    def on_step(step, scene, context):
        if not start_truth:
            for name in followed.values():
                pose = scene.object_pose(name)
                start_truth[name] = (
                    ground_truth_ellipsoid(scene, name).center,
                    pose.translation,
                    pose.rotation,
                )
        tracks = {t.label: t for t in _tracks(runner.diagram, context)}
        for role, name in followed.items():
            track = tracks.get(name)
            if track is None or track.ellipsoid is None:
                continue
            c0, p0, _ = start_truth[name]
            moving = (
                scenario.motion is not None
                and scenario.motion.start_step <= step <= scenario.motion.end_step
                if role == "obstacle"
                else scene.object_pose(name).translation[2] > p0[2] + LIFT_HEIGHT
            )
            if not moving:
                continue
            if not track.visible:
                frozen[role] += 1
            errors[role].append(float(np.linalg.norm(track.center - truth_now(scene, name))))

    result = runner.run(scenario, on_step=on_step)
    return dict(
        kind="moving",
        key=scenario.key,
        success=result.success,
        steps=result.steps,
        error=result.error,
        errors=errors,
        frozen=frozen,
    )


def _stats(values) -> str:
    if not values:
        return "- | - "
    values = np.asarray(values)
    return f"{np.median(values):.3f} | {np.percentile(values, 95):.3f}"


def tables(records: list[dict]) -> str:
    static = [o for r in records if r["kind"] == "static" for o in r["objects"]]
    moving = [r for r in records if r["kind"] == "moving"]
    scenes = sum(r["kind"] == "static" for r in records)
    lines = [
        f"t = 0: {len(static)} fitted objects in {scenes} scenes",
        "",
        "| quantity | median | p95 |",
        "|---|---|---|",
        f"| centroid error (m) | {_stats([o['centroid_error_m'] for o in static])} |",
        f"| geometry enclosed (fraction) | {_stats([o['enclosed'] for o in static])} |",
        f"| volume / bounding box | {_stats([o['volume_over_box'] for o in static])} |",
        f"| volume / true min-volume ellipsoid | "
        f"{_stats([o['volume_over_truth'] for o in static])} |",
        "",
        f"moving: {len(moving)} Level III episodes (expert, tracked_oracle)",
        "",
        "| object | steps | centroid error median (m) | p95 (m) | frozen steps |",
        "|---|---|---|---|---|",
    ]
    for role in ("obstacle", "carried"):
        errors = [e for r in moving for e in r["errors"][role]]
        frozen = sum(r["frozen"][role] for r in moving)
        lines.append(f"| {role} | {len(errors)} | {_stats(errors)} | {frozen} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=Path("results/perception_accuracy.jsonl"))
    parser.add_argument("--static-levels", default="I,II", help="levels of the t = 0 scenes")
    parser.add_argument("--static-episode", type=int, default=0)
    parser.add_argument(
        "--moving-tasks",
        default="spatial:0,object:0,goal:0,long:0",
        help="suite:task pairs whose Level III episodes are tracked while they move",
    )
    parser.add_argument("--moving-episodes", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.benchmark.scenarios import episode_scenarios

    done = {}
    if args.results.exists():
        for line in args.results.read_text().splitlines():
            record = json.loads(line)
            done[(record["kind"], record["key"])] = record
    jobs = []
    for level in filter(None, args.static_levels.split(",")):
        for suite in SUITES:
            for task in range(4):
                jobs.append(
                    ("static", episode_scenarios(suite, task, level, [args.static_episode])[0])
                )
    for pair in filter(None, args.moving_tasks.split(",")):
        suite, task = pair.split(":")
        for scenario in episode_scenarios(suite, int(task), "III", range(args.moving_episodes)):
            jobs.append(("moving", scenario))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    for kind, scenario in jobs:
        if (kind, scenario.key) in done:
            continue
        measure = static_scene if kind == "static" else moving_episode
        record = measure(scenario, args.image_size)
        done[(kind, scenario.key)] = record
        with open(args.results, "a") as f:
            f.write(json.dumps(record) + "\n")
        print(f"{kind} {scenario.key}", file=sys.stderr, flush=True)
    print(tables(list(done.values())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
