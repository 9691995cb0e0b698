"""The scripted expert's control steps on a LIBERO scene, each with what it commanded and what the
end effector did: the data that benchmarks of motion predictions (the arm links' through the
robot-body model, E's through the OSC's response) measure against."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from knows_drake.benchmark.init_states import load_init_states
from knows_drake.cbf.actions import OscActionScaling
from knows_drake.policies.scripted_expert import ScriptedExpert, derive_plan
from knows_drake.sim.libero_setup import suite_task_names, task_bddl_file, task_init_states_file
from knows_drake.sim.robot_body import rotation_vector
from knows_drake.values import Pose


@dataclass(frozen=True)
class ExpertStep:
    """One control step: E's pose and spatial velocity [v_WE; w_WE] before it, the commanded
    delta [dc; dtheta] (m, rad) and E's realised motion over it in the same form."""

    X_WE: Pose
    V_WE: np.ndarray
    commanded: np.ndarray
    realised: np.ndarray


def start_expert_episode(scene, suite: str, task: int, episode: int) -> ScriptedExpert:
    """Resets `scene` (a LiberoScene of the task) to LIBERO's init state `episode` (modulo the
    file's count) and returns the task's scripted expert."""
    name = suite_task_names(suite)[task]
    init_states = load_init_states(task_init_states_file(suite, name))
    scene.reset(init_states[episode % len(init_states)])
    return ScriptedExpert.from_scene(derive_plan(task_bddl_file(suite, name)), scene)


def expert_steps(
    scene, expert: ScriptedExpert, *, noise: float, max_steps: int, rng,
    scaling: OscActionScaling = OscActionScaling(),
) -> Iterator[ExpertStep]:  # fmt: skip
    """Steps `scene` with `expert`'s actions, Gaussian noise of std `noise` on their normalised
    motion (clipped to [-1, 1]), until the task succeeds or `max_steps`."""
    for _ in range(max_steps):
        X_WE, V_WE = scene.X_WE(), scene.end_effector_velocity()
        action = np.array(expert.act(X_WE, scene.gripper_qpos(), scene.object_poses()))
        if noise > 0:
            action[:6] = np.clip(action[:6] + rng.normal(0.0, noise, 6), -1.0, 1.0)
        scene.step(action)
        X_WE_next = scene.X_WE()
        dp, dtheta, _ = scaling.to_physical(action)
        realised = np.concatenate(
            [
                X_WE_next.translation - X_WE.translation,
                rotation_vector(X_WE_next.rotation @ X_WE.rotation.T),
            ]
        )
        yield ExpertStep(X_WE, V_WE, np.concatenate([dp, dtheta]), realised)
        if scene.success():
            return
