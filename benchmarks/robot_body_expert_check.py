"""A quick check of the robot-body models with the scripted expert, without the diagram.

The privileged expert through CbfQp with each body (end_effector, gripper, arm) on SafeLIBERO
episodes; obstacles are the ground-truth ellipsoids of every movable object but the task's
target and destination (as tracked_oracle spares them), fitted at t = 0 and moved with each
object's origin (no rendering, so it runs in seconds per episode on the CPU). Prints one JSON
line per episode and SR, first-contact parts and emergency stops per body. The evaluation of
record is the sweep (`benchmarks/safelibero_sweep.py --robot-body ...`).

    MUJOCO_GL=egl .venv/bin/python benchmarks/robot_body_expert_check.py spatial 0 I 0 6 \\
        end_effector,gripper,arm
"""

import collections
import json
import sys
import time

from knows_drake.benchmark.ground_truth import ground_truth_obstacle, libero_filter_config
from knows_drake.benchmark.scenarios import episode_scenarios, make_scene, reset_scene
from knows_drake.benchmark.tables import contact_part
from knows_drake.cbf import CbfQp, Obstacle
from knows_drake.policies.scripted_expert import (
    ScriptedExpert,
    derive_plan,
    fixed_targets_from_scene,
)
from knows_drake.sim.robot_body import RobotBodyModel, gripper_parts


def main(suite, task, level, first, last, bodies):
    scenarios = episode_scenarios(suite, int(task), level, range(int(first), int(last)))
    scene = make_scene(scenarios[0], cameras=())
    model = RobotBodyModel(scene.model)
    rows = []
    for body in bodies.split(","):
        qp = CbfQp(libero_filter_config(robot_body=body))
        for scenario in scenarios:
            started = time.time()
            reset_scene(scene, scenario)
            plan = derive_plan(scenario.bddl_file)
            expert = ScriptedExpert(plan, fixed_targets=fixed_targets_from_scene(plan, scene))
            reset_scene(scene, scenario)
            spared = {scenario.target_object, scenario.destination}
            names = [n for n in scene.movable_object_names if n not in spared]
            start = {
                n: (ground_truth_obstacle(scene, n).ellipsoid, scene.object_pose(n).translation)
                for n in names
            }
            normals, first_contact, stops, success, steps = {}, None, 0, False, 0
            while steps < scenario.max_steps:
                steps += 1
                X_WE, fingers = scene.X_WE(), scene.gripper_qpos()
                obstacles = [
                    Obstacle(n, e.moved_to(e.center + scene.object_pose(n).translation - p0))
                    for n, (e, p0) in start.items()
                ]
                nominal = expert.act(X_WE, fingers, scene.object_poses())
                parts = None
                if body == "gripper":
                    parts = gripper_parts(X_WE.translation, X_WE.rotation, fingers)
                elif body == "arm":
                    parts = model.parts(scene.arm_joint_positions(), fingers)
                result = qp.filter(
                    nominal, X_WE.translation, X_WE.rotation, obstacles, normals,
                    robot_parts=parts,
                )  # fmt: skip
                normals, stops = result.normals, stops + result.status.emergency_stop
                scene.step(result.action)
                if first_contact is None:
                    for contact in scene.contacts():
                        if contact.object_name in names:
                            first_contact = contact_part(contact.robot_geom)
                            break
                if scene.success():
                    success = True
                    break
            row = dict(
                body=body, key=scenario.key, success=success, steps=steps,
                first_contact=first_contact, stops=stops, wall_s=round(time.time() - started, 1),
            )  # fmt: skip
            print(json.dumps(row), flush=True)
            rows.append(row)
    for body in bodies.split(","):
        mine = [r for r in rows if r["body"] == body]
        parts = collections.Counter(r["first_contact"] for r in mine if r["first_contact"])
        print(
            f"{body:12s} SR {sum(r['success'] for r in mine)}/{len(mine)}  contacts "
            f"{sum(parts.values())}/{len(mine)} {dict(parts)}  emergency stops "
            f"{sum(r['stops'] for r in mine)}"
        )


if __name__ == "__main__":
    main(*sys.argv[1:7])
