"""One episode of the privileged scripted expert on a standard (obstacle-free) LIBERO task,
under SafeLIBERO's protocol: the task's LIBERO init state, env.seed(7), 20 settling steps, at
most 300 control steps (550 for libero_10)."""

from __future__ import annotations

import time

from knows_drake.benchmark.init_states import load_init_states
from knows_drake.policies.demos import max_steps_for, run_until_success
from knows_drake.policies.scripted_expert import Phase, ScriptedExpert, derive_plan
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file

# One scene per worker process, rebuilt only when the task changes (building takes seconds).
_SCENE_CACHE: dict = {}


def _scene_for(suite: str, task: str):
    key = (suite, task)
    if _SCENE_CACHE.get("key") != key:
        if "scene" in _SCENE_CACHE:
            _SCENE_CACHE.pop("scene").close()
        _SCENE_CACHE["scene"] = LiberoScene(task_bddl_file(suite, task), cameras=())
        _SCENE_CACHE["key"] = key
    return _SCENE_CACHE["scene"]


def run_episode(
    suite: str,
    task: str,
    episode: int,
    *,
    max_steps: int | None = None,
    seed: int = 7,
    settle_steps: int = 20,
    trace: bool = False,
) -> dict:
    """One expert episode on one standard LIBERO task; a JSON-ready record."""
    max_steps = max_steps or max_steps_for(suite)
    started = time.perf_counter()
    scene = _scene_for(suite, task)
    init_states = load_init_states(task_init_states_file(suite, task))
    scene.reset(init_states[episode], seed=seed, settle_steps=settle_steps)
    plan = derive_plan(task_bddl_file(suite, task))
    expert = ScriptedExpert.from_scene(plan, scene)
    phases, last_phase, scene_steps = [], [None], [0]

    def act():
        state = expert.state
        phase = (expert.step_index(state), expert.phase(state).name)
        if phase != last_phase[0]:  # a new plan step or phase starts at this control step
            phases.append([scene_steps[0], *phase])
            last_phase[0] = phase
            if trace:
                print(f"  step {scene_steps[0]:3d}: plan step {phase[0]} {phase[1]}", flush=True)
        scene_steps[0] += 1
        return expert.act(scene.X_WE(), scene.gripper_qpos(), scene.object_poses())

    success, steps, policy_seconds = run_until_success(scene, act, max_steps)
    final = expert.state
    return {
        "suite": suite,
        "task": task,
        "episode": episode,
        "success": success,
        "steps": steps,
        "final_plan_step": expert.step_index(final),
        "final_phase": Phase(expert.phase(final)).name,
        "failed_grasps": expert.attempts(final),
        "phases": phases,
        "policy_ms_per_step": 1e3 * policy_seconds / max(steps, 1),
        "wall_s": time.perf_counter() - started,
    }
