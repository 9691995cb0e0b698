"""The scripted expert from perturbed states: how many perturbed starts it finishes.

Each case is one task, one LIBERO init state (layout), one perturbation and one way of taking
over (knows_drake.evaluation.expert_reentry: the arm pushed off the approach or the descent,
the object dropped while carried or let go early, the arm of another episode, the whole state
of another episode mid-way; "labeller" re-enters when its state no longer fits, "reenter"
re-enters once from the observation alone, "stale" is the plain expert without re-entry). No
rendering: physics only. One JSON line per finished case goes to --results as it finishes; a
re-run skips the cases already there.

    python benchmarks/expert_reentry.py --layouts 3 --workers 2 --results reentry.jsonl
    python benchmarks/expert_reentry.py --tasks 0 --layouts 1 --kinds drop_carry
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

from knows_drake.benchmark.jobs import read_results
from knows_drake.evaluation.expert_reentry import KINDS, RESTARTS, run_perturbed_episode
from knows_drake.policies.demos import demo_tasks
from knows_drake.workers import run_jobs

# The six tasks of the shipped house VLA, as indices into demo_tasks().
HOUSE_TASKS = (0, 1, 4, 5, 7, 8)


def _case(job: tuple) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    suite, task, layout, kind, restart = job
    try:
        return run_perturbed_episode(suite, task, layout, kind, restart)
    except Exception as error:  # one broken case must not end the run
        return {
            "suite": suite, "task": task, "layout": layout, "kind": kind, "restart": restart,
            "reached": False, "success": False, "error": f"{type(error).__name__}: {error}",
        }  # fmt: skip


def _key(record: dict) -> tuple:
    return (record["task"], record["layout"], record["kind"], record["restart"])


def table(records: list[dict]) -> str:
    """Per perturbation and way of taking over: finished / perturbed starts, and the median
    steps from the hand-over to success; cases whose trigger was never reached are left out."""
    cells: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for record in records:
        if record.get("reached"):
            cells[(record["kind"], record["restart"])].append(record)
    restarts = [r for r in RESTARTS if any(key[1] == r for key in cells)]
    lines = [
        "| perturbation | " + " | ".join(restarts) + " |",
        "|---|" + "---:|" * len(restarts),
    ]
    totals = {restart: [0, 0] for restart in restarts}
    for kind in KINDS:
        row = []
        for restart in restarts:
            cases = cells.get((kind, restart), [])
            if not cases:
                row.append("-")
                continue
            won = [c for c in cases if c["success"]]
            totals[restart][0] += len(won)
            totals[restart][1] += len(cases)
            steps = statistics.median(c["steps"] for c in won) if won else float("nan")
            row.append(f"{len(won)}/{len(cases)} ({steps:.0f} steps)")
        if any(cell != "-" for cell in row):
            lines.append(f"| {kind} | " + " | ".join(row) + " |")
    lines.append(
        "| all | "
        + " | ".join(f"{won}/{n} ({100.0 * won / max(n, 1):.0f} %)" for won, n in totals.values())
        + " |"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--tasks", default=",".join(map(str, HOUSE_TASKS)),
        help="indices into knows_drake.policies.demos.demo_tasks() (default: the house VLA's six)",
    )  # fmt: skip
    parser.add_argument("--layouts", type=int, default=3, help="LIBERO init states per task")
    parser.add_argument("--first-layout", type=int, default=0)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--restarts", default=",".join(RESTARTS))
    parser.add_argument("--workers", type=int, default=1, help="spawned worker processes")
    parser.add_argument("--results", type=Path, help="JSON-lines file, one line per case")
    args = parser.parse_args(argv)
    all_tasks = demo_tasks()
    tasks = [all_tasks[int(index)] for index in args.tasks.split(",")]
    kinds, restarts = args.kinds.split(","), args.restarts.split(",")
    for name, allowed in ((kinds, KINDS), (restarts, RESTARTS)):
        unknown = set(name) - set(allowed)
        if unknown:
            parser.error(f"unknown {sorted(unknown)}; choose from {', '.join(allowed)}")
    previous = read_results(args.results) if args.results else []
    done = {_key(r) for r in previous}
    requested = [
        (suite, task, layout, kind, restart)
        for suite, task, _ in tasks
        for layout in range(args.first_layout, args.first_layout + args.layouts)
        for kind in kinds
        for restart in restarts
    ]
    jobs = [job for job in requested if job[1:] not in done]
    records = [r for r in previous if _key(r) in {job[1:] for job in requested}]
    out = args.results.open("a") if args.results else None
    started = time.perf_counter()

    def finished(_job, record: dict) -> None:
        records.append(record)
        if out is not None:
            out.write(json.dumps(record) + "\n")
            out.flush()
        outcome = record.get("error") or ("ok" if record["success"] else "FAIL")
        if not record.get("reached") and "error" not in record:
            outcome = "not reached"
        print(
            f"{record['task'][:40]:40s} {record['layout']:3d} {record['kind']:16s} "
            f"{record['restart']:9s} {outcome} {record.get('phase', '')}",
            flush=True,
        )

    try:
        run_jobs(_case, jobs, workers=args.workers, on_result=finished)
    finally:
        if out is not None:
            out.close()
    print(table(records))
    print(f"{len(jobs)} cases run in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
