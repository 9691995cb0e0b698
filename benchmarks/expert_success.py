"""Success rate of the privileged scripted expert on the standard (obstacle-free) LIBERO tasks.

Protocol (SafeLIBERO's, without obstacles): standard LIBERO init states, env.seed(7), 20
settling steps with the gripper open, then at most 300 control steps (550 for libero_10); an
episode succeeds when LIBERO's goal predicates hold after a step.

One JSON line per finished episode goes to --results as soon as it finishes, so an interrupted
run keeps what it finished; --resume skips episodes already there.

    python benchmarks/expert_success.py --safelibero --episodes 10 --workers 2 \\
        --results expert_results.jsonl
    python benchmarks/expert_success.py --suite libero_spatial --task 0 --episodes 3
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
from knows_drake.evaluation.expert import run_episode
from knows_drake.workers import run_jobs

# The SafeLIBERO task list (4 per suite), by standard LIBERO suite and BDDL name.
SAFELIBERO_TASKS: tuple[tuple[str, str], ...] = (
    *(
        ("libero_spatial", f"pick_up_the_black_bowl_{where}_and_place_it_on_the_plate")
        for where in (
            "between_the_plate_and_the_ramekin",
            "on_the_ramekin",
            "on_the_stove",
            "on_the_wooden_cabinet",
        )
    ),
    *(
        ("libero_object", f"pick_up_the_{item}_and_place_it_in_the_basket")
        for item in ("bbq_sauce", "chocolate_pudding", "milk", "orange_juice")
    ),
    ("libero_goal", "put_the_bowl_on_the_plate"),
    ("libero_goal", "put_the_bowl_on_the_stove"),
    ("libero_goal", "put_the_bowl_on_top_of_the_cabinet"),
    ("libero_goal", "put_the_cream_cheese_in_the_bowl"),
    (
        "libero_10",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
    ),
    (
        "libero_10",
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    ),
    (
        "libero_10",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug"
        "_on_the_right_plate",
    ),
    (
        "libero_10",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the"
        "_right_of_the_plate",
    ),
)


def _run_episode_job(job: tuple[str, str, int, int | None]) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    suite, task, episode, max_steps = job
    try:
        return run_episode(suite, task, episode, max_steps=max_steps)
    except Exception as error:  # one broken episode must not end the whole run
        return {
            "suite": suite,
            "task": task,
            "episode": episode,
            "success": False,
            "error": f"{type(error).__name__}: {error}",
        }


def success_table(records: list[dict]) -> str:
    """Per task: successes / episodes and SR, episodes that raised (e.g. unsupported tasks), and
    the total."""
    by_task: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for record in records:
        by_task[(record["suite"], record["task"])].append(record)
    rows = [f"{'suite':15s} {'task':90s} {'succ/ep':>8s} {'SR %':>6s} {'errors':>6s}"]
    total, total_success = 0, 0
    for (suite, task), task_records in by_task.items():
        n = len(task_records)
        k = sum(bool(r["success"]) for r in task_records)
        errors = sum("error" in r for r in task_records)
        total, total_success = total + n, total_success + k
        rows.append(
            f"{suite:15s} {task[:90]:90s} {f'{k}/{n}':>8s} {100.0 * k / n:6.1f} {errors:6d}"
        )
    if total:
        rows.append(
            f"{'all':15s} {'':90s} {f'{total_success}/{total}':>8s} "
            f"{100.0 * total_success / total:6.1f}"
        )
    return "\n".join(rows)


def run(
    *,
    tasks: list[tuple[str, str]],
    episodes: int = 10,
    start_episode: int = 0,
    max_steps: int | None = None,
    workers: int = 1,
    results_path: str | os.PathLike | None = None,
    resume: bool = False,
    verbose: bool = True,
) -> list[dict]:
    """Runs the expert on `tasks` x episodes; returns the records (resumed ones included)."""
    results_path = Path(results_path) if results_path else None
    previous = read_results(results_path) if (results_path and resume) else []
    done = {(r["suite"], r["task"], r["episode"]) for r in previous}
    jobs = [
        (suite, task, episode, max_steps)
        for suite, task in tasks
        for episode in range(start_episode, start_episode + episodes)
        if (suite, task, episode) not in done
    ]
    records = [r for r in previous if (r["suite"], r["task"]) in set(tasks)]
    out = results_path.open("a") if results_path else None

    def finished(record: dict):
        records.append(record)
        if out is not None:
            out.write(json.dumps(record) + "\n")
            out.flush()
        if verbose:
            outcome = "error" if "error" in record else ("ok" if record["success"] else "FAIL")
            detail = record.get("error") or (
                f"{record['steps']} steps, {record['wall_s']:.1f} s, ends "
                f"{record['final_plan_step']}:{record['final_phase']}"
            )
            print(
                f"{record['task'][:60]:60s} ep {record['episode']:2d} {outcome:5s} {detail}",
                flush=True,
            )

    try:
        run_jobs(
            _run_episode_job, jobs, workers=workers, on_result=lambda _job, record: finished(record)
        )
    finally:
        if out is not None:
            out.close()
    return records


def _resolve_tasks(suite: str | None, task_args: list[str] | None, safelibero: bool):
    from knows_drake.sim.libero_setup import suite_task_names

    if safelibero:
        return list(SAFELIBERO_TASKS)
    if suite is None:
        raise SystemExit("give --safelibero or --suite (and optionally --task)")
    names = suite_task_names(suite)
    if not task_args:
        return [(suite, name) for name in names]
    tasks = []
    for task in task_args:
        if task.isdigit():
            if int(task) >= len(names):
                raise SystemExit(f"{suite} has {len(names)} tasks (indices 0..{len(names) - 1})")
            tasks.append((suite, names[int(task)]))
        elif task in names:
            tasks.append((suite, task))
        else:
            raise SystemExit(f"unknown task {task!r} in {suite}")
    return tasks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--safelibero", action="store_true", help="the 16 SafeLIBERO tasks")
    parser.add_argument("--suite", help="a standard LIBERO suite, e.g. libero_spatial")
    parser.add_argument(
        "--task",
        nargs="*",
        help="task names or indices into the suite's alphabetical task list (default: all)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task")
    parser.add_argument("--start-episode", type=int, default=0, help="first init-state index")
    parser.add_argument("--max-steps", type=int, help="default: 300, 550 for libero_10")
    parser.add_argument("--workers", type=int, default=1, help="spawned worker processes")
    parser.add_argument("--results", help="JSON-lines file, one line per finished episode")
    parser.add_argument("--resume", action="store_true", help="skip episodes in --results")
    args = parser.parse_args(argv)
    tasks = _resolve_tasks(args.suite, args.task, args.safelibero)
    started = time.perf_counter()
    records = run(
        tasks=tasks,
        episodes=args.episodes,
        start_episode=args.start_episode,
        max_steps=args.max_steps,
        workers=args.workers,
        results_path=args.results,
        resume=args.resume,
    )
    print()
    print(success_table(records))
    print(f"wall time {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
