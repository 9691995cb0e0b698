"""Success rate of a VLA checkpoint beside the scripted expert, on obstacle-free LIBERO tasks.

The house VLA (default: the checkpoint shipped in the package) and the privileged expert run
the same episodes of the same tasks under SafeLIBERO's protocol without obstacles (LIBERO init
state, env.seed(7), 20 settling steps, at most 300 control steps, 550 for libero_10), No CBF.
A checkpoint trained on sampler-drawn layouts (`demos --layouts sampled`) has seen none of
LIBERO's layouts; the default first episode, 25, is held out from a recording made on LIBERO's
own init states with `demos --episodes 25`.

One JSON line per finished episode goes to --results as soon as it finishes; a re-run skips the
episodes already there.

    python benchmarks/studies/policy_success.py --tasks all --episodes 20 --workers 16 \\
        --results results/policy_success.jsonl
    python benchmarks/studies/policy_success.py --tasks 0,4 --episodes 2 --policies house
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

from knows_drake.benchmark.jobs import read_results
from knows_drake.evaluation.expert import run_episode as run_expert_episode
from knows_drake.workers import run_jobs

FIRST_HELD_OUT_EPISODE = 25

_POLICIES: dict = {}  # per process: checkpoint -> ChunkExecutor


def run_policy_episode(
    checkpoint: str, suite: str, task: str, instruction: str, episode: int, *,
    image_size: int, actions_per_chunk: int, max_steps: int | None = None,
    temporal_ensemble: float | None = None,
) -> dict:  # fmt: skip
    """One episode of the VLA at `checkpoint` ('house' = the shipped one); a JSON-ready record.
    `temporal_ensemble`: infer at every step and apply ACT's weighted mean with this decay
    (TemporalEnsembleExecutor) instead of `actions_per_chunk` actions of each chunk."""
    import torch

    from knows_drake.policies.chunking import ChunkExecutor, TemporalEnsembleExecutor
    from knows_drake.policies.demos import (
        max_steps_for,
        reset_task_scene,
        run_until_success,
        scene_observation,
        task_scene,
    )
    from knows_drake.policies.house_vla import load_house_policy

    torch.set_num_threads(1)  # one episode per core
    key = (checkpoint, actions_per_chunk, temporal_ensemble)
    if key not in _POLICIES:
        policy = load_house_policy(None if checkpoint == "house" else checkpoint)
        _POLICIES[key] = (
            ChunkExecutor(policy, actions_per_chunk)
            if temporal_ensemble is None
            else TemporalEnsembleExecutor(policy, temporal_ensemble)
        )
    executor = _POLICIES[key]
    started = time.perf_counter()
    scene, init_states = task_scene(suite, task, image_size)
    reset_task_scene(scene, init_states, episode)
    executor.reset()
    success, steps, policy_seconds = run_until_success(
        scene,
        lambda: executor.act(scene_observation(scene, instruction))[0],
        max_steps or max_steps_for(suite),
    )
    return {
        "success": success,
        "steps": steps,
        "inferences": executor.inferences,
        "policy_ms_per_step": 1e3 * policy_seconds / max(steps, 1),
        "wall_s": time.perf_counter() - started,
    }


def label(record: dict) -> str:
    """The policy with its weights and the actions it executes per chunk
    ("house@3b3d1211b154 x8"); records without those fields read as
    results.LEGACY_ACTIONS_PER_CHUNK and results.LEGACY_HOUSE_WEIGHTS."""
    from knows_drake.benchmark.results import LEGACY_ACTIONS_PER_CHUNK, recorded_policy_weights

    policy = record["policy"]
    if policy == "expert":
        return "expert"
    weights = recorded_policy_weights(record)
    name = f"{policy}@{weights}" if weights else policy
    if record.get("temporal_ensemble") is not None:
        return f"{name} ensemble {record['temporal_ensemble']:g}"
    return f"{name} x{record.get('actions_per_chunk', LEGACY_ACTIONS_PER_CHUNK)}"


def _job(job: dict) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    fields = {k: job[k] for k in ("policy", "suite", "task", "episode")}
    if job["policy"] != "expert":
        from knows_drake.policies.loading import policy_weights

        fields["actions_per_chunk"] = job["actions_per_chunk"]
        fields["policy_weights"] = policy_weights(job["policy"])
        if job["temporal_ensemble"] is not None:
            fields.update(actions_per_chunk=1, temporal_ensemble=job["temporal_ensemble"])
    try:
        if job["policy"] == "expert":
            record = run_expert_episode(job["suite"], job["task"], job["episode"])
            record = {k: record[k] for k in ("success", "steps", "wall_s")}
        else:
            record = run_policy_episode(
                job["policy"], job["suite"], job["task"], job["instruction"], job["episode"],
                image_size=job["image_size"], actions_per_chunk=job["actions_per_chunk"],
                temporal_ensemble=job["temporal_ensemble"],
            )  # fmt: skip
        return {**fields, **record}
    except Exception as error:  # noqa: BLE001 - one broken episode must not end the run
        return {**fields, "success": False, "error": f"{type(error).__name__}: {error}"}


def table(records: list[dict], policies: list[str]) -> str:
    """One row per task: successes / episodes and SR for each policy label (errors counted)."""
    by = defaultdict(list)
    for r in records:
        by[(r["suite"], r["task"], label(r))].append(r)
    tasks = list(dict.fromkeys((r["suite"], r["task"]) for r in records))
    header = "| suite | task | " + " | ".join(f"{p} SR" for p in policies) + " |"
    lines = [header, "|" + "---|" * (2 + len(policies))]
    totals = defaultdict(lambda: [0, 0])
    for suite, task in tasks:
        cells = []
        for policy in policies:
            runs = by[(suite, task, policy)]
            k = sum(bool(r["success"]) for r in runs)
            totals[policy][0] += k
            totals[policy][1] += len(runs)
            errors = sum("error" in r for r in runs)
            cell = f"{k}/{len(runs)} ({100 * k / len(runs):.0f} %)" if runs else "-"
            cells.append(cell + (f", {errors} errored" if errors else ""))
        lines.append(f"| {suite} | {task[:70]} | " + " | ".join(cells) + " |")
    lines.append(
        "| all | | "
        + " | ".join(
            f"{totals[p][0]}/{totals[p][1]} ({100 * totals[p][0] / max(1, totals[p][1]):.0f} %)"
            for p in policies
        )
        + " |"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    from knows_drake.policies.demos import demo_tasks

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="all", help="'all' or indices into the demo tasks")
    parser.add_argument("--policies", default="house,expert", help="house, expert, or folders")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per task")
    parser.add_argument("--start-episode", type=int, default=FIRST_HELD_OUT_EPISODE)
    parser.add_argument(
        "--actions-per-chunk", type=int, default=None,
        help="actions executed per chunk (default: the house VLA's, as in run)",
    )  # fmt: skip
    parser.add_argument(
        "--temporal-ensemble", type=float, default=None, metavar="DECAY",
        help="infer at every step and apply ACT's weighted mean of the live chunks' predictions "
        "(weights exp(-DECAY i), the oldest first; ACT uses 0.01) instead of --actions-per-chunk",
    )  # fmt: skip
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path)
    args = parser.parse_args(argv)
    from knows_drake.policies.loading import default_actions_per_chunk

    if args.actions_per_chunk is None:
        args.actions_per_chunk = default_actions_per_chunk("house")
    if args.actions_per_chunk < 1:
        parser.error("--actions-per-chunk must be at least 1")
    if args.temporal_ensemble is not None and not args.temporal_ensemble >= 0:
        parser.error("--temporal-ensemble (the decay) must be non-negative")
    from knows_drake.policies.scripted_expert import UnsupportedTaskError, derive_plan
    from knows_drake.sim.libero_setup import task_bddl_file

    tasks = []
    for suite, name, instruction in demo_tasks():
        try:
            derive_plan(task_bddl_file(suite, name))
        except UnsupportedTaskError:
            continue  # the expert cannot do it, so there are no demonstrations of it either
        tasks.append((suite, name, instruction))
    if args.tasks != "all":
        tasks = [tasks[int(i)] for i in args.tasks.split(",")]
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    episodes = range(args.start_episode, args.start_episode + args.episodes)
    previous = read_results(args.results) if args.results else []
    done = {(label(r), r["task"], r["episode"]) for r in previous}
    from knows_drake.policies.loading import policy_weights

    labels = [
        label(
            {
                "policy": p,
                "actions_per_chunk": args.actions_per_chunk,
                "policy_weights": policy_weights(p),
                "temporal_ensemble": args.temporal_ensemble,
            }
        )
        for p in policies
    ]
    jobs = [
        dict(
            policy=policy,
            suite=suite,
            task=name,
            instruction=instruction,
            episode=episode,
            image_size=args.image_size,
            actions_per_chunk=args.actions_per_chunk,
            temporal_ensemble=args.temporal_ensemble,
        )  # fmt: skip
        for suite, name, instruction in tasks
        for episode in episodes
        for policy, tag in zip(policies, labels, strict=True)
        if (tag, name, episode) not in done
    ]
    wanted = {(p, name, e) for p in labels for _, name, _ in tasks for e in episodes}
    records = [r for r in previous if (label(r), r["task"], r["episode"]) in wanted]
    out = args.results.open("a") if args.results else None
    started = time.perf_counter()

    def finished(record):
        records.append(record)
        if out is not None:
            out.write(json.dumps(record) + "\n")
            out.flush()

    try:
        run_jobs(_job, jobs, workers=args.workers, on_result=lambda _job, record: finished(record))
    finally:
        if out is not None:
            out.close()
    print(table(records, labels))
    print(f"episodes {episodes.start}..{episodes.stop - 1}; {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
