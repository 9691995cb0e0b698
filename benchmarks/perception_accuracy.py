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

With --compare-segmenters, held-out scenes (LIBERO's init states, levels I and II, both
cameras, at t = 0) are segmented by the simulator's masks and by the learned segmenter
(knows_drake.perception.learned) on the same frames: per object and camera the learned mask's
IoU with the simulator's (named as the segmenter names it, and with objects of one class matched
first), objects found (IoU >= 0.5), missed and hallucinated (a label the segmenter gives pixels
where the simulator has fewer than --min-pixels), the t = 0 ellipsoid fits from each segmenter's
masks (centroid error, geometry enclosed), and the segmenter's time per frame. --perturb renders
under lighting or table/floor/wall textures that training never saw; --noise corrupts both
segmenters' masks and depth with the perception tests' noise model (PerceptionNoise).

One JSON line per scene goes to --results as soon as it is measured (a re-run resumes); the
tables are printed at the end.

    python benchmarks/perception_accuracy.py --results results/perception_accuracy.jsonl
    python benchmarks/perception_accuracy.py --static-levels I --moving-tasks spatial:0 \\
        --image-size 128
    python benchmarks/perception_accuracy.py --compare-segmenters --static-levels "" \\
        --moving-tasks "" --segmentation-tasks spatial:0,object:0 --segmentation-episodes 0-9 \\
        --results results/segmenter_accuracy.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import zlib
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


# ------------------------------------------------------------------------------------------
# Learned segmenter against the simulator's masks

PERTURBATIONS = ("none", "lighting", "texture")
FOUND_IOU = 0.5  # an object counts as found in a camera when its learned mask reaches this IoU


class _Perturbed:
    """Renders a scene under lighting or arena textures that training never saw (seeded by
    `seed`); the model is restored on exit."""

    _FIELDS = ("light_diffuse", "light_ambient", "light_specular", "light_pos", "light_dir",
               "mat_rgba", "mat_texid", "geom_rgba")  # fmt: skip

    def __init__(self, scene, kind: str, seed: int):
        if kind not in PERTURBATIONS:
            raise ValueError(f"unknown perturbation {kind!r}; choose one of {PERTURBATIONS}")
        self.scene, self.kind, self.rng = scene, kind, np.random.default_rng([seed, 99])

    def __enter__(self):
        model = self.scene.model
        self.saved = {name: getattr(model, name).copy() for name in self._FIELDS}
        rng = self.rng
        if self.kind == "lighting":
            count = model.nlight
            model.light_diffuse[:] = np.clip(
                model.light_diffuse * rng.uniform(0.35, 1.6) * rng.uniform(0.75, 1.25, (count, 3)),
                0,
                1,
            )
            model.light_ambient[:] = np.clip(model.light_ambient + rng.uniform(-0.1, 0.3), 0, 1)
            model.light_pos[:] += rng.normal(0.0, 0.6, (count, 3))
            direction = model.light_dir + rng.normal(0.0, 0.4, (count, 3))
            model.light_dir[:] = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        elif self.kind == "texture":
            geoms = self.scene.geom_ids("arena")
            materials = np.unique(model.geom_matid[geoms])
            materials = materials[materials >= 0]
            textured = materials[model.mat_texid[materials, 1] >= 0]
            if len(textured) > 1:  # the arena's textures shuffled among its materials
                texids = model.mat_texid[textured].copy()
                model.mat_texid[textured] = texids[rng.permutation(len(textured))]
            model.mat_rgba[materials, :3] = rng.uniform(0.3, 1.0, (len(materials), 3))
            plain = geoms[model.geom_matid[geoms] < 0]
            model.geom_rgba[plain, :3] = rng.uniform(0.2, 1.0, (len(plain), 3))
        self.scene._invalidate()  # cached images were rendered before the change
        return self

    def __exit__(self, *exc):
        model = self.scene.model
        for name, value in self.saved.items():
            getattr(model, name)[:] = value
        self.scene._invalidate()


def _noise_model(text: str):
    """'mask_erosion_px=1,depth_noise_std=0.003' -> PerceptionNoise (empty: none)."""
    from knows_drake.perception import PerceptionNoise

    fields = {}
    for item in filter(None, (text or "").split(",")):
        name, value = item.split("=")
        fields[name.strip()] = float(value) if "." in value or "e" in value else int(value)
    return PerceptionNoise(**fields)


_SEGMENTATION_SCENES: dict = {}


def _kept_scene(key, scenario, image_size: int, make_segmenter=lambda scene: None):
    """(scene, make_segmenter(scene)) of `key`, kept for the next scenario of the task; one
    scene at a time (the one before is closed)."""
    from knows_drake.benchmark.scenarios import make_scene

    if key not in _SEGMENTATION_SCENES:
        for scene, _ in _SEGMENTATION_SCENES.values():
            scene.close()
        _SEGMENTATION_SCENES.clear()
        scene = make_scene(scenario, image_size=image_size)
        _SEGMENTATION_SCENES[key] = (scene, make_segmenter(scene))
    return _SEGMENTATION_SCENES[key]


def _segmentation_scene(scenario, image_size: int, weights, device: str = "cpu"):
    """(scene, learned segmenter) per task file, kept for the next scenario of the task."""
    from knows_drake.perception.learned import LearnedSegmenter

    key = (scenario.scene_key, image_size, str(weights), device)
    return _kept_scene(
        key, scenario, image_size,
        lambda scene: LearnedSegmenter.for_scene(scene, weights=weights, device=device),
    )  # fmt: skip


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else float("nan")


def _matched_ious(truth, learned, labels, groups) -> dict[str, float]:
    """Per label: IoU after objects of one class are matched (max total IoU)."""
    from scipy.optimize import linear_sum_assignment

    matched = {}
    for group in groups:
        table = np.array([[_iou(truth.mask(a), learned.mask(b)) for b in group] for a in group])
        table = np.nan_to_num(table)
        rows, columns = linear_sum_assignment(-table)
        for r, c in zip(rows, columns, strict=True):
            matched[group[r]] = float(table[r, c])
    return {label: matched.get(label, _iou(truth.mask(label), learned.mask(label)))
            for label in labels}  # fmt: skip


def _fits(scene, frames, masks, truths: dict, config=None) -> dict:
    from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid
    from knows_drake.perception import ObjectEllipsoidTracker

    state = ObjectEllipsoidTracker(config).initialize(frames, masks)
    fits = {}
    for track in state.tracks:
        if track.ellipsoid is None:
            continue
        if track.label not in truths:
            truths[track.label] = (
                scene.geometry_points(track.label),
                ground_truth_ellipsoid(scene, track.label),
            )
        points, truth = truths[track.label]
        fits[track.label] = dict(
            centroid_error_m=float(np.linalg.norm(track.center - truth.center)),
            enclosed=float(track.ellipsoid.contains(points).mean()),
            volume_over_truth=float(track.ellipsoid.volume / truth.volume),
        )
    return fits


def segmentation_scene(
    scenario, image_size: int, *, weights, perturb: str = "none", noise: str = "",
    min_pixels: int = 12, device: str = "cpu",
) -> dict:  # fmt: skip
    """The learned segmenter against the simulator's masks on one scene at t = 0."""
    from knows_drake.benchmark.scenarios import reset_scene
    from knows_drake.perception import CameraFrame, SimulatorSegmenter
    from knows_drake.perception.learned import SEGMENTER_CLASSES, segmenter_class

    scene, learned = _segmentation_scene(scenario, image_size, weights, device)
    simulator = SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    reset_scene(scene, scenario)
    categories = {n: c for n, c in zip(learned.labels, _categories(scene), strict=True)}
    by_class = {}
    for name in learned.labels:
        by_class.setdefault(segmenter_class(categories[name]), []).append(name)
    groups = [names for cls, names in by_class.items() if cls is not None and len(names) > 1]
    frames, truth_masks, learned_masks, objects, segment_s = [], {}, {}, [], []
    with _Perturbed(scene, perturb, zlib.crc32(scenario.key.encode())):
        for camera in scene.camera_names:
            rgb, depth = np.asarray(scene.rgb(camera)), np.asarray(scene.depth(camera))
            info = scene.camera_info(camera)
            truth = simulator.segment(camera, segmentation=scene.segmentation(camera))
            start = time.perf_counter()
            mine = learned.segment(
                camera, rgb=rgb, depth=depth, camera_info=info, absent=scenario.parked_objects
            )
            segment_s.append(time.perf_counter() - start)
            frames.append(CameraFrame.from_camera_info(info, depth, rgb))
            truth_masks[camera], learned_masks[camera] = truth, mine
            truth_counts, mine_counts = truth.pixel_counts(), mine.pixel_counts()
            matched = _matched_ious(truth, mine, learned.labels, groups)
            for label in learned.labels:
                seen, given = truth_counts.get(label, 0), mine_counts.get(label, 0)
                if seen < min_pixels and given < min_pixels:
                    continue
                objects.append(
                    dict(
                        camera=camera, label=label, category=categories[label],
                        pixels=int(seen), learned_pixels=int(given),
                        iou=_iou(truth.mask(label), mine.mask(label)),
                        iou_matched=matched[label],
                        hallucinated=bool(seen < min_pixels <= given),
                        has_class=segmenter_class(categories[label]) in SEGMENTER_CLASSES,
                    )
                )  # fmt: skip
    fits, truths = {}, {}
    for name, masks in (("simulator", truth_masks), ("learned", learned_masks)):
        rng = np.random.default_rng([7, zlib.crc32(scenario.key.encode())])
        noisy_frames, noisy_masks = _noise_model(noise).apply(frames, masks, 0.0, rng)
        fits[name] = _fits(scene, noisy_frames, noisy_masks, truths)
    return dict(
        kind="segmentation", key=f"{scenario.key}|{perturb}|{noise}", scene=scenario.key,
        perturb=perturb, noise=noise, weights=str(weights), objects=objects, fits=fits,
        segment_s=segment_s, device=device,
    )  # fmt: skip


def hidden_side_scene(scenario, image_size: int) -> dict:
    """The t = 0 fits of one scene from the simulator's masks, with each hidden-side model
    (TrackerConfig.hidden_side) on the same frames."""
    from knows_drake.benchmark.scenarios import reset_scene
    from knows_drake.perception import CameraFrame, SimulatorSegmenter, TrackerConfig
    from knows_drake.perception.tracker import HIDDEN_SIDE_MODELS

    scene, _ = _kept_scene((scenario.scene_key, image_size, "hidden_side"), scenario, image_size)
    simulator = SimulatorSegmenter(scene.instance_names, scene.movable_object_names)
    reset_scene(scene, scenario)
    frames, masks = [], {}
    for camera in scene.camera_names:
        depth = np.asarray(scene.depth(camera))
        frames.append(CameraFrame.from_camera_info(scene.camera_info(camera), depth))
        masks[camera] = simulator.segment(camera, segmentation=scene.segmentation(camera))
    truths = {}
    fits = {
        model: _fits(scene, frames, masks, truths, TrackerConfig(hidden_side=model))
        for model in HIDDEN_SIDE_MODELS
    }
    return dict(kind="hidden_side", key=scenario.key, fits=fits)


def hidden_side_tables(records: list[dict]) -> str:
    """Per hidden-side model: the t = 0 fits' enclosure, size and centroid error, over every
    fitted object and over SafeLIBERO's obstacles alone (what the filter keeps the robot off)."""
    lines = [
        f"t = 0 fits from the simulator's masks, {len(records)} scenes:",
        "",
        "| hidden side | objects | enclosed median / mean / p10 | volume / true MVEE median / "
        "p90 | centroid error median / p95 (m) |",
        "|---|---|---|---|---|",
    ]
    for which, chosen in (("", lambda label: True), (" (obstacles)", _is_obstacle)):
        for model in records[0]["fits"]:
            fits = [f for r in records for k, f in r["fits"][model].items() if chosen(k)]
            enclosed = [f["enclosed"] for f in fits]
            volume = [f["volume_over_truth"] for f in fits]
            error = [f["centroid_error_m"] for f in fits]
            lines.append(
                f"| {model}{which} | {len(fits)} | {np.median(enclosed):.3f} / "
                f"{np.mean(enclosed):.3f} / {np.percentile(enclosed, 10):.3f} | "
                f"{np.median(volume):.2f} / {np.percentile(volume, 90):.2f} | "
                f"{np.median(error):.4f} / {np.percentile(error, 95):.4f} |"
            )
    return "\n".join(lines)


def _is_obstacle(label: str) -> bool:
    return "_obstacle" in label  # SafeLIBERO's added objects: "moka_pot_obstacle_1"


def _categories(scene) -> list[str]:
    from knows_drake.perception.learned import scene_object_categories

    categories = scene_object_categories(scene.env.env)
    return [categories[name] for name in scene.movable_object_names]


def _quantiles(values) -> str:
    values = np.asarray([v for v in values if np.isfinite(v)])
    if not len(values):
        return "- | - | -"
    return f"{np.median(values):.3f} | {np.percentile(values, 10):.3f} | {len(values)}"


def segmentation_tables(records: list[dict]) -> str:
    lines = []
    for perturb in PERTURBATIONS:
        for noise in sorted({r["noise"] for r in records}):
            chosen = [r for r in records if r["perturb"] == perturb and r["noise"] == noise]
            if not chosen:
                continue
            objects = [o for r in chosen for o in r["objects"]]
            present = [o for o in objects if not o["hallucinated"]]
            found = [o for o in present if o["iou_matched"] >= FOUND_IOU]
            hallucinated = [o for o in objects if o["hallucinated"]]
            times = [t for r in chosen for t in r["segment_s"]]
            lines += [
                f"perturbation {perturb}, noise {noise or 'none'}: {len(chosen)} scenes, "
                f"{len(present)} (object, camera) pairs seen by the simulator's masks",
                "",
                "| quantity | median | p10 | n |",
                "|---|---|---|---|",
                f"| mask IoU, named | {_quantiles([o['iou'] for o in present])} |",
                f"| mask IoU, same-class matched | "
                f"{_quantiles([o['iou_matched'] for o in present])} |",
                f"| mask IoU, objects of >= 100 px | "
                f"{_quantiles([o['iou_matched'] for o in present if o['pixels'] >= 100])} |",
                "",
                f"found (IoU >= {FOUND_IOU}): {len(found)} / {len(present)} "
                f"({100 * len(found) / max(len(present), 1):.1f} %), missed "
                f"{len(present) - len(found)}, hallucinated {len(hallucinated)}; segmenter "
                f"{1e3 * np.median(times):.1f} ms per frame (median)",
                "",
                "| t = 0 fit from | objects | centroid error median (m) | p95 (m) | "
                "enclosed median | p10 |",
                "|---|---|---|---|---|---|",
            ]
            for name in ("simulator", "learned"):
                fits = [f for r in chosen for f in r["fits"][name].values()]
                errors = np.asarray([f["centroid_error_m"] for f in fits])
                enclosed = np.asarray([f["enclosed"] for f in fits])
                if not len(fits):
                    lines.append(f"| {name} | 0 | - | - | - | - |")
                    continue
                lines.append(
                    f"| {name} masks | {len(fits)} | {np.median(errors):.4f} | "
                    f"{np.percentile(errors, 95):.4f} | {np.median(enclosed):.3f} | "
                    f"{np.percentile(enclosed, 10):.3f} |"
                )
            shared = [
                (r["fits"]["simulator"][k]["centroid_error_m"], f["centroid_error_m"])
                for r in chosen
                for k, f in r["fits"]["learned"].items()
                if k in r["fits"]["simulator"]
            ]
            if shared:
                ratio = np.median([b for _, b in shared]) / max(
                    np.median([a for a, _ in shared]), 1e-9
                )
                lines.append(
                    f"\nobjects both fit: {len(shared)}; learned / simulator median centroid "
                    f"error {ratio:.2f}x"
                )
            lines.append("")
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
    parser.add_argument(
        "--compare-segmenters", action="store_true",
        help="the learned segmenter against the simulator's masks on held-out scenes",
    )  # fmt: skip
    parser.add_argument("--segmentation-tasks", default="all", help="suite:index list, or all")
    parser.add_argument("--segmentation-levels", default="I,II")
    parser.add_argument("--segmentation-episodes", default="0-49", help="LIBERO init states")
    parser.add_argument("--weights", type=Path, help="learned segmenter weights (default: shipped)")
    parser.add_argument(
        "--perturb", default="none", help=f"comma list of {', '.join(PERTURBATIONS)}"
    )
    parser.add_argument(
        "--noise", default="", help="PerceptionNoise fields, e.g. mask_erosion_px=1,"
        "depth_noise_std=0.003 (applied to both segmenters' masks and the depth)",
    )  # fmt: skip
    parser.add_argument("--min-pixels", type=int, default=12, help="smaller masks: not seen")
    parser.add_argument(
        "--compare-hidden-side", action="store_true",
        help="the t = 0 scenes' fits with each TrackerConfig.hidden_side model side by side",
    )  # fmt: skip
    parser.add_argument("--segmenter-device", default="cpu", help="the learned network's device")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from knows_drake.benchmark.scenarios import episode_scenarios

    done = {}
    if args.results.exists():
        for line in args.results.read_text().splitlines():
            record = json.loads(line)
            done[(record["kind"], record["key"])] = record
    jobs = []
    static_kind = "hidden_side" if args.compare_hidden_side else "static"
    for level in filter(None, args.static_levels.split(",")):
        for suite in SUITES:
            for task in range(4):
                jobs.append(
                    (static_kind, episode_scenarios(suite, task, level, [args.static_episode])[0])
                )
    for pair in filter(None, args.moving_tasks.split(",")):
        suite, task = pair.split(":")
        for scenario in episode_scenarios(suite, int(task), "III", range(args.moving_episodes)):
            jobs.append(("moving", scenario))
    if args.compare_segmenters:
        from knows_drake.benchmark.segmentation_frames import parse_tasks
        from knows_drake.evaluation.options import episode_list
        from knows_drake.perception.learned import DEFAULT_WEIGHTS

        weights = args.weights or DEFAULT_WEIGHTS
        episodes = episode_list(args.segmentation_episodes)
        for suite, task in parse_tasks(args.segmentation_tasks):
            for level in filter(None, args.segmentation_levels.split(",")):
                for scenario in episode_scenarios(suite, task, level, episodes):
                    for perturb in filter(None, args.perturb.split(",")):
                        jobs.append(("segmentation", (scenario, perturb)))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    for kind, scenario in jobs:
        if kind == "segmentation":
            scenario, perturb = scenario
            key = f"{scenario.key}|{perturb}|{args.noise}"
            if (kind, key) in done:
                continue
            record = segmentation_scene(
                scenario, args.image_size, weights=weights, perturb=perturb, noise=args.noise,
                min_pixels=args.min_pixels, device=args.segmenter_device,
            )  # fmt: skip
        else:
            key = scenario.key
            if (kind, key) in done:
                continue
            measure = {
                "static": static_scene, "moving": moving_episode, "hidden_side": hidden_side_scene
            }[kind]  # fmt: skip
            record = measure(scenario, args.image_size)
        done[(kind, key)] = record
        with open(args.results, "a") as f:
            f.write(json.dumps(record) + "\n")
        print(f"{kind} {key}", file=sys.stderr, flush=True)
    records = list(done.values())
    if any(r["kind"] in ("static", "moving") for r in records):
        print(tables([r for r in records if r["kind"] in ("static", "moving")]))
    if any(r["kind"] == "hidden_side" for r in records):
        print(hidden_side_tables([r for r in records if r["kind"] == "hidden_side"]))
    if any(r["kind"] == "segmentation" for r in records):
        print(segmentation_tables([r for r in records if r["kind"] == "segmentation"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
