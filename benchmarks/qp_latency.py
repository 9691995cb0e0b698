"""Per-step latency of the CBF-QP filter at 1, 10 and 50 obstacles, before and after a change.

The states are those of closed-loop rollouts (goal-reaching end effector through a cluster of
obstacle ellipsoids, moved exactly by each filtered action), so the filter sees the mix of free
and constrained steps a controller sees. Two end effectors: "point" (a 2 cm sphere) and
"gripper" (LIBERO's Panda gripper ellipsoid, libero_filter_config()). "dense" clusters pack the
obstacles around the path (as tests/test_filter_certificate.py's R5 does); "sparse" ones scatter
them over a 70 cm cube. Times are for the whole filter step: wall time as the filter measures it
(status.solve_time_s) and this thread's CPU time around the call (robust to other processes on
a shared machine). Paper (KNOWS, OSQP, RTX PRO 6000 host): 11.4 ms.

`--bodies end_effector,gripper,arm` measures the robot-body models instead, on the Panda arm
(robosuite's model, moved through MuJoCo's kinematics as the OSC's kinematic model says) with
obstacles clustered on the paths of its parts towards a goal: the same scenes for every body,
the body model's own cost (kinematics, Jacobians) left out of the times:

    .venv/bin/python benchmarks/qp_latency.py --bodies end_effector,gripper,arm \
        --obstacles 1,5,10 --solvers active_set,osqp,clarabel

`--solvers`: "active_set" is the filter as it is configured by default (each QP solved first by
the compiled dual active-set method, OSQP through the MathematicalProgram where that fails); a
Drake solver's name measures that solver on every step's QP.

`--baseline PATH` measures the same scenes with the package found at PATH (e.g. a worktree of
an earlier commit) in a subprocess, so that the "before" rows come from the same run:

    .venv/bin/python benchmarks/qp_latency.py --baseline /work/baseline
"""

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from knows_drake.benchmark.ground_truth import libero_filter_config
from knows_drake.cbf import CbfQp, CbfQpConfig, Obstacle
from knows_drake.geometry import Ellipsoid
from knows_drake.kinematic import (
    apply_delta_action,
    goal_reaching_action,
    random_reach_scene,
    random_rotation,
)

PAPER_OSQP_MS = 11.4
TARGET_P99_MS = 5.0  # 50 obstacles
TARGET_ARM_MEDIAN_MS = 1.0  # the arm body (7 or more parts), 10 obstacles


def make_filter(config, solver: str) -> CbfQp:
    """ "active_set": the filter as configured by default (the compiled dual active-set method
    first, OSQP through the MathematicalProgram where it fails); any other name: that solver
    every step (the compiled method off, where the code measured has it)."""
    if solver == "active_set":
        return CbfQp(config)
    if hasattr(config, "compiled_qp"):
        config = dataclasses.replace(config, compiled_qp=False)
    return CbfQp(config, solver=solver)


def configs():
    return {"point": CbfQpConfig(ee_semi_axes=[0.02] * 3), "gripper": libero_filter_config()}


def cluster_scene(rng, qp, num_obstacles, dense):
    """A reach scene whose path crosses the first obstacle, with the others scattered near it
    (none overlapping the end effector's start ellipsoid or within 3 cm of the goal)."""
    while True:
        scene = random_reach_scene(rng)
        robot = qp.end_effector_ellipsoid(scene.p_WE0, np.eye(3))
        if not _overlaps(robot, scene.obstacle.ellipsoid):
            break
    obstacles = [scene.obstacle]
    spread = 0.25 if dense else 0.35
    while len(obstacles) < num_obstacles:
        candidate = Ellipsoid(
            rng.uniform(-spread, spread, 3), random_rotation(rng), rng.uniform(0.02, 0.06, 3)
        )
        if candidate.inflated(0.03).contains(scene.p_WG).any():
            continue
        if not _overlaps(robot.inflated(0.01), candidate):
            obstacles.append(Obstacle(f"o{len(obstacles)}", candidate))
    return scene, obstacles


def _overlaps(a, b) -> bool:
    """Gilitschenski and Hanebeck's separating function on a grid (a scene filter only)."""
    if np.linalg.norm(a.center - b.center) > a.semi_axes.max() + b.semi_axes.max():
        return False
    v = b.center - a.center
    return (
        min(
            1.0 - v @ np.linalg.solve(a.shape_matrix / (1 - s) + b.shape_matrix / s, v)
            for s in np.linspace(0.01, 0.99, 99)
        )
        >= 0.0
    )


def measure(config_name, solver, num_obstacles, dense, episodes, steps, seed):
    qp = make_filter(configs()[config_name], solver)
    rng = np.random.default_rng(seed)
    wall, cpu, certify, solved, stops, certificates = [], [], [], 0, 0, {}
    for episode in range(-1, episodes):  # episode -1 warms up (kernels, solver libraries)
        if episode == 0:
            wall, cpu, certify, solved, stops, certificates = [], [], [], 0, 0, {}
        scene, obstacles = cluster_scene(rng, qp, num_obstacles, dense)
        p_WE, R_WE, normals = scene.p_WE0, np.eye(3), {}
        for _ in range(steps):
            nominal = goal_reaching_action(p_WE, scene.p_WG)
            start = time.thread_time()
            result = qp.filter(nominal, p_WE, R_WE, obstacles, normals)
            cpu.append(time.thread_time() - start)
            status = result.status
            wall.append(status.solve_time_s)
            certify.append(getattr(status, "certificate_time_s", float("nan")))
            solved += status.solved
            stops += status.emergency_stop
            kind = getattr(status, "certificate", "n/a") or (
                "stop" if status.emergency_stop else ""
            )
            certificates[kind] = certificates.get(kind, 0) + 1
            normals = result.normals
            p_next, R_WE = apply_delta_action(p_WE, R_WE, result.action, qp.config.scaling)
            at_rest = np.array_equal(p_next, p_WE) and not status.solved
            p_WE = p_next
            if at_rest or np.linalg.norm(p_WE - scene.p_WG) < 1e-3:
                break
    wall_ms, cpu_ms = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return dict(
        config=config_name,
        scenes="dense" if dense else "sparse",
        obstacles=num_obstacles,
        solver=solver,
        steps=len(wall_ms),
        solved_share=solved / len(wall_ms),
        median_ms=float(np.median(wall_ms)),
        p99_ms=float(np.percentile(wall_ms, 99)),
        max_ms=float(wall_ms.max()),
        cpu_median_ms=float(np.median(cpu_ms)),
        cpu_p99_ms=float(np.percentile(cpu_ms, 99)),
        certificate_median_ms=float(np.median(certify)) * 1e3,
        emergency_stops=int(stops),
        certificates=certificates,
    )


_PANDA = {}


def _panda_body():
    """The Panda's body model (robosuite's robot alone), built once."""
    if not _PANDA:
        from knows_drake.sim.robot_body import RobotBodyModel, panda_model

        _PANDA["body"] = RobotBodyModel(panda_model())
    return _PANDA["body"]


def body_scene(rng, body, num_obstacles):
    """A start configuration near the Panda's home, a goal for E, and obstacles on the paths
    of random parts towards it (each part's centre moved by J_PE along the goal), none within
    1 cm of any part of the arm body now."""
    from knows_drake.sim.robot_body import PANDA_HOME_Q

    q = np.array(PANDA_HOME_Q) + rng.uniform(-0.2, 0.2, 7)
    fingers = np.array([0.02, -0.02])
    parts = body.parts(q, fingers)
    p_WE, _ = body.end_effector_pose()
    goal = p_WE + rng.uniform([-0.2, -0.2, -0.25], [0.2, 0.2, 0.05])
    obstacles = []
    while len(obstacles) < num_obstacles:
        part = parts[rng.integers(len(parts))]
        centre = (
            part.ellipsoid.center
            + rng.uniform(0.3, 0.9) * (part.J_PE[:3, :3] @ (goal - p_WE))
            + rng.uniform(-0.08, 0.08, 3)
        )
        candidate = Ellipsoid(centre, random_rotation(rng), rng.uniform(0.02, 0.06, 3))
        if not any(_overlaps(p.ellipsoid.inflated(0.01), candidate) for p in parts):
            obstacles.append(Obstacle(f"o{len(obstacles)}", candidate))
    return q, fingers, goal, obstacles


def measure_body(robot_body, solver, num_obstacles, episodes, steps, seed):
    body = _panda_body()
    config = libero_filter_config(robot_body=robot_body)
    qp = make_filter(config, solver)
    rng = np.random.default_rng(seed)
    for episode in range(-1, episodes):  # episode -1 warms up (kernels, solver libraries)
        if episode <= 0:
            wall, cpu, certify, solved, stops, certificates = [], [], [], 0, 0, {}
        q, fingers, goal, obstacles = body_scene(rng, body, num_obstacles)
        normals = {}
        for _ in range(steps):
            parts = body.parts(q, fingers, arm=robot_body == "arm")
            p_WE, R_WE = body.end_effector_pose()
            nominal = goal_reaching_action(p_WE, goal)
            robot_parts = None if robot_body == "end_effector" else parts
            start = time.thread_time()
            result = qp.filter(nominal, p_WE, R_WE, obstacles, normals, robot_parts=robot_parts)
            cpu.append(time.thread_time() - start)
            status = result.status
            wall.append(status.solve_time_s)
            certify.append(status.certificate_time_s)
            solved += status.solved
            stops += status.emergency_stop
            kind = status.certificate or ("stop" if status.emergency_stop else "")
            certificates[kind] = certificates.get(kind, 0) + 1
            normals = result.normals
            step = np.concatenate(
                [
                    result.action[:3] * config.max_translation,
                    result.action[3:6] * config.max_rotation,
                ]
            )
            if not step.any() or np.linalg.norm(goal - p_WE) < 1e-3:
                break
            q = body.tracked(q, fingers, step)
    wall_ms, cpu_ms = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return dict(
        config=robot_body,
        scenes="panda",
        obstacles=num_obstacles,
        solver=solver,
        parts=len(status.part_names),
        steps=len(wall_ms),
        solved_share=solved / len(wall_ms),
        median_ms=float(np.median(wall_ms)),
        p95_ms=float(np.percentile(wall_ms, 95)),
        p99_ms=float(np.percentile(wall_ms, 99)),
        max_ms=float(wall_ms.max()),
        cpu_median_ms=float(np.median(cpu_ms)),
        cpu_p95_ms=float(np.percentile(cpu_ms, 95)),
        cpu_p99_ms=float(np.percentile(cpu_ms, 99)),
        certificate_median_ms=float(np.median(certify)) * 1e3,
        emergency_stops=int(stops),
        certificates=certificates,
    )


BODY_HEADER = (
    f"{'body':>12} {'parts':>5} {'obst':>5} {'solver':>8} {'steps':>6} {'solved':>7} "
    f"{'med ms':>7} {'p95 ms':>7} {'cpu med':>8} {'cpu p95':>8} {'cert med':>8} {'stops':>6}"
)


def print_body_row(r):
    print(
        f"{r['config']:>12} {r['parts']:>5} {r['obstacles']:>5} {r['solver']:>8} "
        f"{r['steps']:>6} {r['solved_share']:>7.0%} {r['median_ms']:>7.2f} {r['p95_ms']:>7.2f} "
        f"{r['cpu_median_ms']:>8.2f} {r['cpu_p95_ms']:>8.2f} {r['certificate_median_ms']:>8.2f} "
        f"{r['emergency_stops']:>6}",
        flush=True,
    )


def run_body_rows(args):
    print(BODY_HEADER)
    print("-" * len(BODY_HEADER))
    rows = []
    for robot_body in args.bodies.split(","):
        for num_obstacles in (int(m) for m in args.obstacles.split(",")):
            for solver in args.solvers.split(","):
                rows.append(
                    measure_body(
                        robot_body, solver, num_obstacles, args.episodes, args.steps,
                        seed=num_obstacles,
                    )
                )  # fmt: skip
                print_body_row(rows[-1])
    arm = [r for r in rows if r["config"] == "arm" and r["obstacles"] == 10]
    for r in arm:
        print(
            f"target: arm body, 10 obstacles, median <= {TARGET_ARM_MEDIAN_MS} ms; measured "
            f"{r['solver']} {r['median_ms']:.2f} ms (wall), {r['cpu_median_ms']:.2f} ms (CPU)"
        )
    return rows


def run_rows(args):
    rows = []
    for dense in (True, False) if args.scenes == "both" else (args.scenes == "dense",):
        for config_name in args.configs.split(","):
            for num_obstacles in (int(m) for m in args.obstacles.split(",")):
                for solver in args.solvers.split(","):
                    rows.append(
                        measure(
                            config_name,
                            solver,
                            num_obstacles,
                            dense,
                            args.episodes,
                            args.steps,
                            seed=num_obstacles,
                        )
                    )
                    if args.worker:
                        print(json.dumps(rows[-1]), flush=True)
                    else:
                        print_row("after", rows[-1])
    return rows


HEADER = (
    f"{'code':>6} {'EE':>8} {'scenes':>6} {'obst':>5} {'solver':>8} {'steps':>6} {'solved':>7} "
    f"{'med ms':>7} {'p99 ms':>7} {'max ms':>7} {'cpu med':>8} {'cpu p99':>8} {'cert med':>8} "
    f"{'stops':>6}"
)


def print_row(code, r):
    print(
        f"{code:>6} {r['config']:>8} {r['scenes']:>6} {r['obstacles']:>5} {r['solver']:>8} "
        f"{r['steps']:>6} {r['solved_share']:>7.0%} {r['median_ms']:>7.2f} {r['p99_ms']:>7.2f} "
        f"{r['max_ms']:>7.1f} {r['cpu_median_ms']:>8.2f} {r['cpu_p99_ms']:>8.2f} "
        f"{r.get('certificate_median_ms', float('nan')):>8.2f} "
        f"{r['emergency_stops']:>6}",
        flush=True,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=80)
    parser.add_argument("--obstacles", default="1,10,50")
    parser.add_argument(
        "--solvers",
        default="active_set,osqp",
        help="active_set (the default filter: compiled first, OSQP behind) and/or Drake solvers "
        "used every step (osqp, clarabel, ...)",
    )
    parser.add_argument("--configs", default="point,gripper")
    parser.add_argument("--scenes", choices=("dense", "sparse", "both"), default="both")
    parser.add_argument(
        "--bodies", help="measure these robot bodies (end_effector,gripper,arm) on the Panda"
    )
    parser.add_argument("--baseline", help="also measure the package at this path (before)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)

    if args.worker:
        run_rows(args)
        return
    print(
        f"CBF-QP filter latency per control step ({platform.processor() or 'cpu'}, "
        f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {args.episodes} rollouts x "
        f"up to {args.steps} steps per row)"
    )
    if args.bodies:
        rows = run_body_rows(args)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(dict(bodies=rows), f, indent=2)
        return
    print(HEADER)
    print("-" * len(HEADER))
    before = []
    if args.baseline:
        worker_args = [
            f"--{name}={getattr(args, name)}"
            for name in ("episodes", "steps", "obstacles", "solvers", "configs", "scenes")
        ]
        env = dict(os.environ, PYTHONPATH=args.baseline)
        process = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--worker", *worker_args],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=args.baseline,
        )
        for line in process.stdout.splitlines():
            if line.startswith("{"):
                before.append(json.loads(line))
                print_row("before", before[-1])
    after = run_rows(args)
    worst = [r for r in after if r["obstacles"] == 50]
    if worst:
        print(
            f"target: p99 <= {TARGET_P99_MS} ms per step at 50 obstacles; measured p99 "
            + ", ".join(f"{r['config']}/{r['scenes']} {r['p99_ms']:.2f} ms" for r in worst)
            + f" (wall); paper {PAPER_OSQP_MS} ms"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(before=before, after=after), f, indent=2)


if __name__ == "__main__":
    main()
