"""How well the robot-body model predicts each part's one-step motion under LIBERO's OSC.

Runs the privileged scripted expert on standard LIBERO tasks (and, with --noise, the same with
Gaussian noise on its translation and rotation, for faster and less regular motion), and at every
control step compares each part's actual motion (ellipsoid centre and rotation, from the joint
positions before and after the step) with two predictions from the body model at the step's start:

- kinematic: J_PE times the end-effector motion the OSC actually achieved over the step. This is
  the error the body model adds (pseudo-inverse instead of the OSC's dynamics, null-space motion,
  curvature over one step); it sizes the links' margin.
- commanded: J_PE times the commanded motion, as the filter predicts it. Its error also holds
  the OSC's lag behind the command, which the end effector's own barrier has as well.

Error per part and step: |dc error| + a_max |dtheta error| (a bound on how far any point of the
part's ellipsoid moved from where the prediction put it; a_max its longest semi-axis). Also the
smallest singular value of E's Jacobian at every step, against the floor below which the arm
body's prediction is not trusted (SINGULAR_VALUE_FLOOR).

    MUJOCO_GL=egl .venv/bin/python benchmarks/arm_prediction.py [--episodes 2] [--noise 0.3]
"""

import argparse
import json
import time

import numpy as np

from knows_drake.policies.expert_motion import expert_steps, start_expert_episode
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.sim.libero_setup import suite_task_names, task_bddl_file
from knows_drake.sim.robot_body import (
    SINGULAR_VALUE_FLOOR,
    RobotBodyModel,
    rotation_vector,
)

TASKS = (("libero_spatial", 0), ("libero_spatial", 1), ("libero_object", 1), ("libero_object", 3))


def motion(before, after) -> np.ndarray:
    """[dc; dtheta] of an ellipsoid between two poses (centre, rotation)."""
    return np.concatenate(
        [after.center - before.center, rotation_vector(after.rotation @ before.rotation.T)]
    )


def surface_error(error6, semi_axes) -> float:
    return float(np.linalg.norm(error6[:3]) + np.max(semi_axes) * np.linalg.norm(error6[3:]))


def run_episode(scene, body, suite, task, episode, *, noise, max_steps, rng):
    expert = start_expert_episode(scene, suite, task, episode)
    rows = []
    q_gripper = scene.gripper_qpos()
    parts = body.parts(scene.arm_joint_positions(), q_gripper)
    for step in expert_steps(scene, expert, noise=noise, max_steps=max_steps, rng=rng):
        # E's Jacobian at the step's start: the body model was last posed before the step.
        singular_value = body.end_effector_min_singular_value()
        rows.append({"part": "", "singular_value": singular_value})
        # The fingers' own sliding is left out (their ellipsoids enclose one step's travel):
        # the parts after the step with the fingers where they were.
        held = body.parts(scene.arm_joint_positions(), q_gripper)
        for part, moved in zip(parts, held, strict=True):
            actual = motion(part.ellipsoid, moved.ellipsoid)
            a = part.ellipsoid.semi_axes
            rows.append(
                {
                    "part": part.name,
                    "moved": surface_error(actual, a),
                    "kinematic": surface_error(actual - part.J_PE @ step.realised, a),
                    "commanded": surface_error(actual - part.J_PE @ step.commanded, a),
                    "near_singular": singular_value < SINGULAR_VALUE_FLOOR,
                }
            )
        q_gripper = scene.gripper_qpos()
        parts = body.parts(scene.arm_joint_positions(), q_gripper)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task and noise")
    parser.add_argument("--noise", type=float, default=0.3, help="std of the noisy runs' action")
    parser.add_argument("--max-steps", type=int, default=220)
    parser.add_argument("--json", help="append the table as one JSON line to this file")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows, started = [], time.perf_counter()
    for suite, task in TASKS:
        scene = LiberoScene(task_bddl_file(suite, suite_task_names(suite)[task]), cameras=())
        body = RobotBodyModel(scene.model)
        for noise in (0.0, args.noise):
            for episode in range(args.episodes):
                rows += run_episode(
                    scene, body, suite, task, episode,
                    noise=noise, max_steps=args.max_steps, rng=rng,
                )  # fmt: skip
        scene.close()
    singular = np.array([r["singular_value"] for r in rows if not r["part"]])
    rows = [r for r in rows if r["part"]]
    table = {
        "singular_value": {
            "steps": len(singular),
            "min_p1_p5_p50": [round(float(x), 4) for x in np.percentile(singular, [0, 1, 5, 50])],
            "below_floor": int((singular < SINGULAR_VALUE_FLOOR).sum()),
        }
    }
    print(f"{len(rows)} part-steps in {time.perf_counter() - started:.0f} s")
    print(
        f"E's Jacobian, smallest singular value over {len(singular)} steps: min / p1 / p5 / p50 "
        f"{' / '.join(f'{x:.3f}' for x in table['singular_value']['min_p1_p5_p50'])}; "
        f"{table['singular_value']['below_floor']} steps below the floor {SINGULAR_VALUE_FLOOR}"
    )
    print(f"{'part':8s} {'steps':>6s} {'moved p50/p95':>16s} {'kinematic p50/p95/p99/max':>28s}"
          f" {'commanded p50/p95':>18s}   (mm)")  # fmt: skip
    for name in dict.fromkeys(r["part"] for r in rows):
        mine = [r for r in rows if r["part"] == name]
        stats = {
            k: np.array([r[k] for r in mine]) * 1e3 for k in ("moved", "kinematic", "commanded")
        }
        q = {k: np.percentile(v, [50, 95, 99, 100]) for k, v in stats.items()}
        table[name] = {k: [round(float(x), 3) for x in v] for k, v in q.items()}
        print(
            f"{name:8s} {len(mine):6d} {q['moved'][0]:7.2f}/{q['moved'][1]:<7.2f}"
            f" {q['kinematic'][0]:7.3f}/{q['kinematic'][1]:.3f}/{q['kinematic'][2]:.3f}"
            f"/{q['kinematic'][3]:.3f}    {q['commanded'][0]:7.2f}/{q['commanded'][1]:.2f}"
        )
    near = [r for r in rows if r["near_singular"] and r["part"].startswith("link")]
    if near:
        errors = np.array([r["kinematic"] for r in near]) * 1e3
        table["links_below_floor"] = {
            "part_steps": len(near),
            "kinematic_p50_p95_max": [
                round(float(x), 3) for x in np.percentile(errors, [50, 95, 100])
            ],
        }
        quantiles = " / ".join(f"{x:.3f}" for x in np.percentile(errors, [50, 95, 100]))
        print(f"links on the {len(near)} part-steps below the floor: kinematic p50 / p95 / max "
              f"{quantiles} mm")  # fmt: skip
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps({"episodes": args.episodes, "noise": args.noise, **table}) + "\n")


if __name__ == "__main__":
    main()
