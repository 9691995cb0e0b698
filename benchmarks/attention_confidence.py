"""Attention as a confidence signal: how well statistics of the policy's attention, recorded
passively in episodes it drives, predict whether the episode succeeds (the paper's Fig. 3).

Episodes are driven by a method that does not read attention (`--drive naive`, the default, or
`no_cbf`); the diagram also carries the tracker and the attention target estimator with their
outputs only exported (MakeSafeLiberoDiagram's passive_attention), so control is that
method's own. Each fresh attention frame logs the step, every tracked object's attention mass
and unoccluded area, and the normalised entropy of the agent-view grid; each episode logs its
success, its steps, its first grasp (the first step at which the target is lifted 3 cm above
where it started; knows_drake.attention.head_selection.LIFTED_M) and its first touch (the first
step a gripper geom touches the target, recorded for reference only). The statistics, their ROC
AUC for success with a stratified percentile-bootstrap 95 % CI and the ROC curves are
knows_drake.evaluation.confidence_scoring's; the table sits beside the paper's AUCs (80
long-suite episodes).

    python benchmarks/attention_confidence.py --cells object:3:I,spatial:1:III --episodes 20 \\
        --first-episode 30 --workers 1 --results results/attention_confidence.jsonl
    python benchmarks/attention_confidence.py --results results/attention_confidence.jsonl \\
        --table-only

Records are appended one episode at a time, so an interrupted run resumes, skipping finished
episodes (of the same drive and policy); errored episodes are kept in the file and left out of
the table. The ROC figure goes beside the results (same name, .png) unless `--figure` says.
`--early-max-steps N` caps every episode's early window at step N: successful episodes end at
their success, so "the first third" is shorter for them than for failures that run to the step
limit, and the cap gives both the same window.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

from knows_drake.benchmark.jobs import read_results
from knows_drake.benchmark.tasks import parse_cells
from knows_drake.evaluation.confidence_scoring import (
    normalised_entropy,
    plot_roc,
    statistic_aucs,
    table,
    usable_episodes,
)
from knows_drake.workers import run_jobs

DRIVES = ("naive", "no_cbf")


def record_episode(job: dict) -> dict:
    """One episode driven by `job["drive"]` with the attention watched; its record
    (JSON-ready)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from knows_drake.attention.head_selection import LIFTED_M
    from knows_drake.benchmark.scenarios import episode_scenarios
    from knows_drake.evaluation import EvaluationOptions, episode_runner

    (scenario,) = episode_scenarios(job["suite"], job["task"], job["level"], (job["episode"],))
    if job.get("max_steps"):  # a shortened episode (tests, smoke runs): not the benchmark's
        scenario = dataclasses.replace(scenario, max_steps=job["max_steps"])
    options = EvaluationOptions(
        suite=job["suite"], task=job["task"], level=job["level"], methods=(job["drive"],),
        policy=job["policy"], image_size=job["image_size"], passive_attention=True,
        attention_unit=tuple(job["attention_unit"]) if job.get("attention_unit") else None,
    )  # fmt: skip
    runner = episode_runner(job["drive"], scenario, options)
    estimate_port = runner.diagram.GetOutputPort("target_estimate")
    attention_port = runner.diagram.GetOutputPort("attention")
    target = scenario.target_object
    frames, marks = [], {"start_height": None, "first_grasp_step": None, "first_touch_step": None}

    def record_frame(step, context):
        grid = attention_port.Eval(context).grid
        if grid is None:
            return  # no inference at this tick: no fresh frame
        estimate = estimate_port.Eval(context)
        frames.append(
            {
                "step": step,
                "mass": dict(estimate.frame_mass),
                "area": dict(estimate.frame_area),
                "entropy": normalised_entropy(grid),
                "estimated_target": estimate.target,
            }
        )

    def on_start(scene, context):
        marks["start_height"] = scene.object_pose(target).translation[2]
        record_frame(0, context)  # the chunk inferred at t = 0

    def on_step(step, scene, context):
        height = scene.object_pose(target).translation[2]
        if marks["first_grasp_step"] is None and height > marks["start_height"] + LIFTED_M:
            marks["first_grasp_step"] = step
        if marks["first_touch_step"] is None and any(
            contact.object_name == target and contact.robot_part == "gripper"
            for contact in scene.contacts()
        ):
            marks["first_touch_step"] = step
        record_frame(step, context)

    started = time.perf_counter()
    result = runner.run(scenario, on_step=on_step, on_start=on_start)
    return {
        **job,
        "key": scenario.key,
        "target_object": target,
        "destination": scenario.destination,
        "success": result.success,
        "collision": result.collision,
        "error": result.error,
        "steps": result.steps,
        "max_steps": scenario.max_steps,
        "first_grasp_step": marks["first_grasp_step"],
        "first_touch_step": marks["first_touch_step"],
        "frames": frames,
        "wall_s": time.perf_counter() - started,
    }


def pending_jobs(
    cells, episodes, *, drive, policy, image_size, done, attention_unit=None
) -> list[dict]:
    """The episodes not in `done` ((key, drive, policy) triples), episode by episode across
    the cells, so that a run cut short still has every cell."""
    return [
        {"suite": suite, "task": task, "level": level, "episode": episode, "policy": policy,
         "image_size": image_size, "drive": drive, "attention_unit": attention_unit}
        for episode in episodes
        for suite, task, level in cells
        if (f"{suite}/{task}/{level}/{episode}", drive, policy) not in done
    ]  # fmt: skip


def summary(records: list[dict]) -> str:
    """One line: the episodes scored, their outcomes, drives and frames."""
    episodes = usable_episodes(records)
    successes = sum(bool(record["success"]) for record in episodes)
    drives = sorted({record.get("drive", "?") for record in episodes})
    frames = sum(len(record["frames"]) for record in episodes)
    without = sum(not record["frames"] for record in episodes)
    return (
        f"{len(episodes)} episodes ({successes} succeeded, {len(episodes) - successes} failed; "
        f"{len(records) - len(episodes)} errored left out), driven by {', '.join(drives) or '-'}; "
        f"{frames} attention frames, {without} episodes without one"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="object:3:I,spatial:1:III")
    parser.add_argument("--episodes", type=int, default=20, help="per cell")
    parser.add_argument("--first-episode", type=int, default=30)
    parser.add_argument("--policy", default="house")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument(
        "--attention-unit", help="LAYER,HEAD the attention is read from (needed for pi0.5); "
        "default: the checkpoint's selected unit",
    )  # fmt: skip
    parser.add_argument(
        "--drive", choices=DRIVES, default="naive",
        help="the method that controls the episodes (attention is only watched)",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=Path("results/attention_confidence.jsonl"))
    parser.add_argument("--figure", type=Path, help="the ROC PNG; default: --results as .png")
    parser.add_argument(
        "--beta", type=float, help="the density's area exponent; default: the estimator's"
    )
    parser.add_argument(
        "--early-max-steps", type=int,
        help="cap the early window at this step (the same length for every episode); default: "
        "the first grasp or the first third, whichever is earlier",
    )  # fmt: skip
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="of the bootstrap")
    parser.add_argument("--table-only", action="store_true", help="re-score --results only")
    args = parser.parse_args(argv)
    try:
        cells = parse_cells(args.cells)
    except ValueError as error:
        parser.error(str(error))
    if args.episodes < 0 or args.resamples < 1:
        parser.error("--episodes must be >= 0 and --resamples >= 1")
    attention_unit = None
    if args.attention_unit:
        try:
            attention_unit = [int(x) for x in args.attention_unit.split(",")]
        except ValueError:
            attention_unit = []
        if len(attention_unit) != 2:
            parser.error(f"--attention-unit {args.attention_unit!r}: give LAYER,HEAD, e.g. 9,0")
    if args.early_max_steps is not None and args.early_max_steps < 0:
        parser.error(f"--early-max-steps must be >= 0, got {args.early_max_steps}")
    if args.beta is not None and not math.isfinite(args.beta):
        parser.error(f"--beta must be finite, got {args.beta}")
    if args.table_only and not args.results.is_file():
        parser.error(f"--table-only: no results file {args.results}")
    args.results.parent.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        done = {
            (record["key"], record.get("drive"), record.get("policy"))
            for record in read_results(args.results)
        }
        episodes = range(args.first_episode, args.first_episode + args.episodes)
        jobs = pending_jobs(
            cells, episodes, drive=args.drive, policy=args.policy, image_size=args.image_size,
            done=done, attention_unit=attention_unit,
        )  # fmt: skip
        print(f"{len(jobs)} episodes to run", flush=True)

        def finished(record):
            with args.results.open("a") as out:
                out.write(json.dumps(record) + "\n")
            error = f", error {record['error']}" if record["error"] else ""
            print(
                f"{record['key']}: success {record['success']}, {record['steps']} steps, "
                f"{len(record['frames'])} frames, first grasp {record['first_grasp_step']}, "
                f"{record['wall_s']:.0f} s{error}",
                flush=True,
            )

        run_jobs(
            record_episode, jobs, workers=args.workers,
            on_result=lambda _job, record: finished(record),
        )  # fmt: skip
    records = read_results(args.results)
    print(summary(records) + "\n")
    aucs = statistic_aucs(
        records, beta=args.beta, early_max_steps=args.early_max_steps,
        resamples=args.resamples, seed=args.seed,
    )  # fmt: skip
    print(table(aucs))
    figure = args.figure or args.results.with_suffix(".png")
    title = f"{len(usable_episodes(records))} episodes, {args.results.name}"
    if plot_roc(aucs, figure, title=title):
        print(f"\nROC curves: {figure}")
    else:
        print("\nno statistic has a defined AUC: no ROC figure written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
