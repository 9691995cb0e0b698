"""The scripted expert from states it did not reach itself: perturbed episodes.

One episode: the expert drives a standard (obstacle-free) LIBERO task from a LIBERO init state
(SafeLIBERO's protocol: env.seed(7), 20 settling steps) until the perturbation's trigger, the
perturbation drives the arm for a few ticks, then the expert takes over again, at most
`max_steps` more steps, until LIBERO's goal predicates hold. Perturbations (`KINDS`), each drawn
from a generator seeded by (task, layout, kind):

- "approach_offset": 10 ticks into APPROACH, 4-7 ticks of a saturated push sideways and down
  (and a turn of the wrist): the arm off the expert's path mid-approach, often low beside
  the objects;
- "descend_offset": 5 ticks into DESCEND, 2-4 ticks of a horizontal push: the hand low beside
  the object instead of above the grasp;
- "drop_carry": 5 ticks into CARRY, the gripper opened for 8 ticks: the object dropped while
  carried;
- "open_early": 3 ticks into LIFT, the gripper opened for 6 ticks while the hand keeps rising:
  the object let go before it is carried;
- "other_episode": before the first tick, the arm and fingers set to where the expert had
  them at a random step (20-110) of its run on another layout of the task (the next init
  state): a state from a different episode's trajectory, imposed on this layout;
- "mid_episode": the whole simulator state at a random step (20-110) of the expert's run on
  the next init state, objects (a held one too) included: the expert takes over mid-episode
  with no memory of it.

How the expert takes over (`RESTARTS`): "labeller", the ExpertLabeller that watched every tick
(the expert's own until the perturbation), re-entering when its state no longer fits; "reenter",
`ScriptedExpert.reenter` from the observation alone at the hand-over (no memory), then the plain
expert; "stale", the plain expert stepped along every tick as if it had acted (for
"other_episode": from its initial state), the baseline without re-entry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from knows_drake.benchmark.init_states import load_init_states
from knows_drake.evaluation.expert import _scene_for
from knows_drake.policies.demos import max_steps_for
from knows_drake.policies.scripted_expert import (
    ExpertLabeller,
    Phase,
    ScriptedExpert,
    derive_plan,
)
from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file

KINDS = (
    "approach_offset",
    "descend_offset",
    "drop_carry",
    "open_early",
    "other_episode",
    "mid_episode",
)
RESTARTS = ("labeller", "reenter", "stale")
PERTURBATION_SEED = 33_000
ROBOT_QPOS = 9  # 7 arm joints, 2 fingers: the first qpos (and qvel) of a LIBERO state
OPEN, CLOSE = -1.0, 1.0


@dataclass(frozen=True)
class Trigger:
    """The perturbation starts once the expert has spent `ticks` ticks in `phase`."""

    phase: Phase
    ticks: int


_TRIGGERS = {
    "approach_offset": Trigger(Phase.APPROACH, 10),
    "descend_offset": Trigger(Phase.DESCEND, 5),
    "drop_carry": Trigger(Phase.CARRY, 5),
    "open_early": Trigger(Phase.LIFT, 3),
}


def perturbation_actions(kind: str, rng: np.random.Generator) -> list[np.ndarray]:
    """The actions the perturbation executes instead of the expert's (none for "other_episode"
    and "mid_episode", which set the simulator's state instead)."""
    actions = []
    if kind == "approach_offset":
        heading = rng.uniform(-np.pi, np.pi)
        direction = np.array([np.cos(heading), np.sin(heading), -rng.uniform(0.3, 1.0)])
        action = np.zeros(7)
        action[:3] = direction / np.linalg.norm(direction)
        action[5] = rng.uniform(-0.6, 0.6)
        action[6] = OPEN
        actions = [action] * int(rng.integers(4, 8))
    elif kind == "descend_offset":
        heading = rng.uniform(-np.pi, np.pi)
        action = np.array([np.cos(heading), np.sin(heading), 0.0, 0.0, 0.0, 0.0, OPEN])
        actions = [action] * int(rng.integers(2, 5))
    elif kind == "drop_carry":
        actions = [np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, OPEN])] * 8
    elif kind == "open_early":
        actions = [np.array([0.0, 0.0, 0.4, 0.0, 0.0, 0.0, OPEN])] * 6
    elif kind not in ("other_episode", "mid_episode"):
        raise ValueError(f"unknown perturbation {kind!r}; choose one of {', '.join(KINDS)}")
    return actions


def _expert(plan, scene) -> ScriptedExpert:
    return ScriptedExpert.from_scene(plan, scene)


def _observation(scene):
    return scene.X_WE(), scene.gripper_qpos(), scene.object_poses()


def expert_state_at(suite: str, task: str, layout: int, step: int) -> np.ndarray:
    """The simulator state `[time, qpos, qvel]` after `step` steps of the expert on init state
    `layout` of the task (or when it succeeds, if sooner)."""
    scene = _scene_for(suite, task)
    init_states = load_init_states(task_init_states_file(suite, task))
    scene.reset(init_states[layout % len(init_states)])
    expert = _expert(derive_plan(task_bddl_file(suite, task)), scene)
    for _ in range(step):
        scene.step(expert.act(*_observation(scene)))
        if scene.success():
            break
    return np.array(scene.mujoco_state())


def impose_robot_state(scene, robot_qpos) -> None:
    """Sets the arm and fingers to `robot_qpos` (at rest), everything else as it is."""
    state = np.array(scene.mujoco_state())
    nq = scene.model.nq
    state[1 : 1 + ROBOT_QPOS] = robot_qpos
    state[1 + nq : 1 + nq + ROBOT_QPOS] = 0.0
    scene.reset(state, settle_steps=0)


def run_perturbed_episode(
    suite: str,
    task: str,
    layout: int,
    kind: str,
    restart: str,
    *,
    max_steps: int | None = None,
    seed: int = PERTURBATION_SEED,
) -> dict:
    """One perturbed episode (module docstring); a JSON-ready record. "reached" is False when
    the expert never got to the perturbation's trigger (nothing was perturbed)."""
    if restart not in RESTARTS:
        raise ValueError(f"unknown restart {restart!r}; choose one of {', '.join(RESTARTS)}")
    started = time.perf_counter()
    rng = np.random.default_rng([seed, layout, KINDS.index(kind), sum(map(ord, task))])
    actions = perturbation_actions(kind, rng)
    scene = _scene_for(suite, task)
    init_states = load_init_states(task_init_states_file(suite, task))
    plan = derive_plan(task_bddl_file(suite, task))
    record = {"suite": suite, "task": task, "layout": layout, "kind": kind, "restart": restart}
    lead_steps = 0
    if kind in ("other_episode", "mid_episode"):
        step = int(rng.integers(20, 111))
        other = expert_state_at(suite, task, layout + 1, step)
        if kind == "other_episode":
            scene.reset(init_states[layout % len(init_states)])
            impose_robot_state(scene, other[1 : 1 + ROBOT_QPOS])
        else:
            scene.reset(other, settle_steps=0)
        record["other_step"] = step
        labeller = ExpertLabeller(_expert(plan, scene), reentry=restart != "stale")
    else:
        scene.reset(init_states[layout % len(init_states)])
        labeller = ExpertLabeller(_expert(plan, scene), reentry=restart != "stale")
        trigger = _TRIGGERS[kind]
        limit = max_steps_for(suite)
        while lead_steps < limit:
            state, expert = labeller.state, labeller.expert
            if (
                state is not None
                and expert.phase(state) == trigger.phase
                and expert.ticks_in_phase(state) >= trigger.ticks
            ):
                break
            scene.step(labeller.label(*_observation(scene)))
            lead_steps += 1
            if scene.success():
                break
        if scene.success() or lead_steps >= limit:
            return {**record, "reached": False, "success": False, "wall_s": 0.0}
        for action in actions:  # the labeller watches (memory), the perturbation drives
            labeller.label(*_observation(scene))
            scene.step(action)
    expert = labeller.expert
    observation = _observation(scene)
    if restart == "reenter":
        state = expert.reenter(*observation)
    else:
        state = labeller.state if labeller.state is not None else expert.initial_state()
        if restart == "labeller" and labeller.state is not None:
            reason = expert.inconsistency(state, *observation, rest_z=labeller.rest_z)
            record["reason"] = reason
            if reason is not None:
                state = expert.reenter(*observation, state=state, rest_z=labeller.rest_z)
        elif restart == "labeller":
            state = expert.reenter(*observation, rest_z=labeller.rest_z)
    record["phase"] = expert.phase(state).name
    record["step_index"] = expert.step_index(state)
    success, steps = False, 0
    max_steps = max_steps or max_steps_for(suite)
    while steps < max_steps and not success:
        steps += 1
        if restart == "labeller":
            action = labeller.label(*_observation(scene))
        else:
            action, state = expert.step(state, *_observation(scene))
            labeller.state = state
        scene.step(action)
        success = scene.success()
    return {
        **record,
        "reached": True,
        "lead_steps": lead_steps,
        "perturbation_steps": len(actions),
        "success": success,
        "steps": steps,
        "reentries": labeller.reentries if restart == "labeller" else None,
        "reasons": labeller.reasons if restart == "labeller" else None,
        "final_phase": expert.phase(labeller.state).name,
        "wall_s": time.perf_counter() - started,
    }
