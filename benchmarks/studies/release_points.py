"""Where a filtered policy lets go: the grasp and release steps of SafeLIBERO episodes.

Why do the filtered methods fail where the policy alone succeeds (benchmarks/RESULTS.md, "Why
filtered episodes fail")? For each episode this logs the policy's gripper command, the
end-effector's position and the object's height every control step, and reports the first step
at which the policy opens the gripper while carrying the object, and how far (horizontally)
the end effector then is from the task's destination. A release far from the destination is a
policy that was pushed off its path and let go, not a filter that stopped it.

One JSON line per finished episode goes to --results as soon as it finishes; a re-run skips the
episodes already there (by method, cell and episode).

    python benchmarks/studies/release_points.py --cells object:1:I --methods no_cbf,naive \\
        --episodes 30-32 --results results/release_points.jsonl
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from knows_drake.evaluation.studies import release_point, summary
from knows_drake.workers import run_jobs


def run_episode(job: dict) -> dict:
    from knows_drake.evaluation import EvaluationOptions, episode_runner, scenarios_for

    options = EvaluationOptions(
        suite=job["suite"], task=job["task"], level=job["level"], methods=(job["method"],),
        episodes=(job["episode"],), policy=job["policy"],
        actions_per_chunk=job["actions_per_chunk"],
    )  # fmt: skip
    scenario = scenarios_for(options)[0]
    runner = episode_runner(job["method"], scenario, options)
    diagram = runner.diagram
    policy = diagram.GetSubsystemByName("policy")
    scene_system = diagram.GetSubsystemByName("scene")
    filter_system = (
        diagram.GetSubsystemByName("cbf_qp_filter")
        if diagram.HasSubsystemNamed("cbf_qp_filter")
        else None
    )
    log, deflected, rest = [], 0, {}

    def on_step(step, scene, context):
        nonlocal deflected
        action = policy.GetOutputPort("action").Eval(policy.GetMyContextFromRoot(context))
        X_WE = scene_system.GetOutputPort("X_WE").Eval(scene_system.GetMyContextFromRoot(context))
        p_WD = scene.object_pose(scenario.destination).translation
        z = float(scene.object_pose(scenario.target_object).translation[2])
        rest.setdefault("z", z)  # where the object rests, read after the first step
        log.append((step, float(action[6]), X_WE.translation().copy(), p_WD.copy(), z - rest["z"]))
        if filter_system is not None:
            status = filter_system.GetOutputPort("status").Eval(
                filter_system.GetMyContextFromRoot(context)
            )
            deflected += status.intervention > 1e-3

    result = runner.run(scenario, on_step=on_step)
    return dict(
        job,
        success=result.success,
        collision=result.collision,
        steps=result.steps,
        deflected_steps=deflected,
        policy_weights=result.policy_weights,
        error=result.error,
        **release_point(log),
    )


def main(argv=None) -> int:
    from knows_drake.evaluation import episode_list

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="object:1:I", help="suite:task:level,...")
    parser.add_argument("--methods", default="no_cbf,naive")
    parser.add_argument("--policy", default="house")
    parser.add_argument("--actions-per-chunk", type=int, default=8)
    parser.add_argument("--episodes", default="30-32", help="'5', '10-19' or '3,7,9'")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--results", type=Path, default=Path("results/release_points.jsonl"))
    args = parser.parse_args(argv)
    rows = []
    if args.results.exists():
        rows = [json.loads(line) for line in args.results.read_text().splitlines() if line]
    done = {(r["method"], r["suite"], r["task"], r["level"], r["episode"]) for r in rows}
    jobs = []
    for cell in args.cells.split(","):
        suite, task, level = cell.split(":")
        for method in args.methods.split(","):
            for episode in episode_list(args.episodes):
                job = dict(
                    method=method, suite=suite, task=int(task), level=level, episode=episode,
                    policy=args.policy, actions_per_chunk=args.actions_per_chunk,
                )  # fmt: skip
                if (method, suite, int(task), level, episode) not in done:
                    jobs.append(job)
    args.results.parent.mkdir(parents=True, exist_ok=True)

    def finished(row):
        rows.append(row)
        with args.results.open("a") as out:
            out.write(json.dumps(row) + "\n")
        print(json.dumps({k: row[k] for k in ("method", "episode", "success", "release_step",
                                              "release_distance_m")}), flush=True)  # fmt: skip

    run_jobs(
        run_episode, jobs, workers=args.workers, on_result=lambda _job, record: finished(record)
    )
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
