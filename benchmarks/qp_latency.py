"""Per-step latency of the CBF-QP filter for 1, 2, 5 and 10 obstacles and each QP solver.

The states are those of closed-loop rollouts (goal-reaching point end effector through a cluster
of obstacle ellipsoids), so the filter sees the mix of free and constrained steps a controller
sees. "all" covers every step; "solved" only the steps where the nominal action was unsafe and the
QP was solved. Times are for the whole filter step (validation, barriers, coefficient updates,
solve, checks), measured by the filter itself. Paper (KNOWS, OSQP, RTX PRO 6000 host): 11.4 ms.

    .venv/bin/python benchmarks/qp_latency.py [--episodes 20] [--solvers osqp,clarabel,scs]
"""

import argparse
import json
import platform
import time

import numpy as np

from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle, available_solver_names
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import random_reach_scene, random_rotation, rollout_goal_reaching

PAPER_OSQP_MS = 11.4
TARGET_MS = 0.5  # 10 obstacles, OSQP, 2-core development CPU


def cluster_scene(rng, num_obstacles):
    """A reach scene whose path crosses the first obstacle, with the others scattered near it."""
    scene = random_reach_scene(rng)
    obstacles = [scene.obstacle]
    while len(obstacles) < num_obstacles:
        center = rng.uniform(-0.35, 0.35, 3)
        candidate = Ellipsoid(center, random_rotation(rng), rng.uniform(0.02, 0.06, 3))
        if not candidate.inflated(0.05).contains(np.vstack([scene.p_WE0, scene.p_WG])).any():
            obstacles.append(Obstacle(f"o{len(obstacles)}", candidate))
    return scene, obstacles


def measure(solver, num_obstacles, episodes, steps, seed):
    qp = CbfQp(CbfQpConfig(ee_semi_axes=[0.02] * 3), solver=solver)
    rng = np.random.default_rng(seed)
    all_times, solved_times, stops = [], [], 0
    for _ in range(episodes):
        scene, obstacles = cluster_scene(rng, num_obstacles)
        rollout = rollout_goal_reaching(
            qp, p_WE0=scene.p_WE0, p_WG=scene.p_WG, obstacles=obstacles, steps=steps
        )
        for status in rollout.statuses[: rollout.simulated_steps]:
            all_times.append(status.solve_time_s)
            if status.solved:
                solved_times.append(status.solve_time_s)
            stops += status.emergency_stop
    return np.array(all_times) * 1e3, np.array(solved_times) * 1e3, stops


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--obstacles", default="1,2,5,10")
    parser.add_argument("--solvers", default=",".join(available_solver_names()))
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)

    print(
        f"CBF-QP filter latency per control step ({platform.processor() or 'cpu'}, "
        f"{args.episodes} rollouts x up to {args.steps} steps per row)"
    )
    header = (
        f"{'obstacles':>9} {'solver':>9} {'steps':>6} {'solved':>7} "
        f"{'median ms':>10} {'p95 ms':>8} {'solved med':>11} {'solved p95':>11} {'e-stops':>8}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for num_obstacles in (int(m) for m in args.obstacles.split(",")):
        for solver in args.solvers.split(","):
            start = time.perf_counter()
            all_ms, solved_ms, stops = measure(
                solver, num_obstacles, args.episodes, args.steps, seed=num_obstacles
            )
            row = dict(
                obstacles=num_obstacles,
                solver=solver,
                steps=len(all_ms),
                solved_share=len(solved_ms) / len(all_ms),
                median_ms=float(np.median(all_ms)),
                p95_ms=float(np.percentile(all_ms, 95)),
                solved_median_ms=float(np.median(solved_ms)) if len(solved_ms) else float("nan"),
                solved_p95_ms=float(np.percentile(solved_ms, 95))
                if len(solved_ms)
                else float("nan"),
                emergency_stops=int(stops),
                wall_s=time.perf_counter() - start,
            )
            rows.append(row)
            print(
                f"{num_obstacles:>9} {solver:>9} {row['steps']:>6} {row['solved_share']:>7.0%} "
                f"{row['median_ms']:>10.3f} {row['p95_ms']:>8.3f} "
                f"{row['solved_median_ms']:>11.3f} {row['solved_p95_ms']:>11.3f} "
                f"{row['emergency_stops']:>8}",
                flush=True,
            )
    print(
        f"{'paper':>9} {'osqp':>9} {'':>6} {'':>7} {PAPER_OSQP_MS:>10.1f}   (KNOWS Table 2, "
        f"safety QP per step)"
    )
    osqp10 = [r for r in rows if r["solver"] == "osqp" and r["obstacles"] == 10]
    if osqp10:
        r = osqp10[0]
        print(
            f"target: < {TARGET_MS} ms for 10 obstacles with OSQP; measured median "
            f"{r['median_ms']:.3f} ms (all steps), {r['solved_median_ms']:.3f} ms (solved steps); "
            f"{PAPER_OSQP_MS / r['solved_median_ms']:.0f}x below the paper's {PAPER_OSQP_MS} ms"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
