"""The benchmark's episode protocol over a built SafeLIBERO diagram: reset the layout, set
what the method needs for the episode (the Naive snapshot, what a tracked method spares),
step at 20 Hz until success or the step limit, and watch both collision rules."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram

from knows_drake.benchmark.ground_truth import ground_truth_obstacle
from knows_drake.benchmark.methods import SPARE_MODES, method_spec
from knows_drake.benchmark.metrics import CollisionMonitor, episode_result
from knows_drake.benchmark.results import EpisodeResult
from knows_drake.benchmark.scenarios import reset_scene
from knows_drake.cbf.actions import added_rotation
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.values import CONTROL_PERIOD


def privileged_targets(scenario) -> tuple[str, ...]:
    """The objects the task moves or places onto: never obstacles for the oracle methods."""
    return tuple(name for name in (scenario.target_object, scenario.destination) if name)


@dataclass
class EpisodeRunner:
    """Runs episodes of one task and level with one method (a name in
    knows_drake.benchmark.methods): the scene and the diagram are built once and reused
    (building a LIBERO scene takes seconds)."""

    method: str
    diagram: Diagram
    scene: LiberoScene
    policy_name: str
    policy_weights: str | None = None  # recorded with each result (loading.policy_weights)

    def __post_init__(self):
        self.spec = method_spec(self.method)
        self.simulator = Simulator(self.diagram)
        self.scene_system = self.diagram.GetSubsystemByName("scene")
        if self.diagram.HasSubsystemNamed("cbf_qp_filter") != self.spec.filtered:
            raise ValueError(
                f"method {self.method!r} {'needs' if self.spec.filtered else 'has no'} a "
                "cbf_qp_filter, and the diagram disagrees: build it with MakeSafeLiberoDiagram"
            )
        # Recorded with each result: how often a VLA re-plans changes what it does.
        policy = self.diagram.GetSubsystemByName("policy")
        self._actions_per_chunk = getattr(policy, "actions_per_chunk", None)
        config = (
            self.diagram.GetSubsystemByName("cbf_qp_filter").qp.config
            if self.spec.filtered
            else None
        )
        self._initial_normal = config.initial_normal if config is not None else None
        self._robot_body = config.robot_body if config is not None else None
        self._recovery_step = config.recovery_step if config is not None else None
        self._plant = config.plant if config is not None else None
        # The tracker's settings are a tracked method's (result_setting); a tracker that only
        # watches another method's episode (passive attention) is not part of its setting.
        tracker = (
            self.diagram.GetSubsystemByName("ellipsoid_tracker")
            if self.spec.tracked and self.diagram.HasSubsystemNamed("ellipsoid_tracker")
            else None
        )
        self._segmenter = tracker.segmenter_name if tracker is not None else None
        self._hidden_side = tracker.config.hidden_side if tracker is not None else None

    def run(
        self, scenario, *, on_step=None, on_start=None, spare: str | None = None
    ) -> EpisodeResult:
        """One episode of `scenario` (a knows_drake.benchmark.scenarios.EpisodeScenario).

        `on_step(step, scene, context)`, if given, is called after every control step (e.g. for
        video, or to read a subsystem through `context`); `on_start(scene, context)` once the
        episode is set up, before the first step. `spare` (one of
        knows_drake.benchmark.methods.SPARE_MODES) overrides what a tracked method spares, for
        benchmarks that study KNOWS' estimator on episodes it does not steer. Any exception
        inside the episode ends it as errored, with the reason; the caller's sweep goes on.
        """
        if spare not in SPARE_MODES:
            raise ValueError(f"spare must be one of {SPARE_MODES}, got {spare!r}")
        if spare and not self.spec.tracked:
            raise ValueError(f"spare={spare!r} needs a tracked method, not {self.method!r}")
        spare = spare or self.spec.spared
        start = time.perf_counter()
        fields = dict(
            key=scenario.key,
            method=self.method,
            policy=self.policy_name,
            suite=scenario.suite,
            task_index=scenario.task_index,
            level=scenario.level,
            episode=scenario.episode,
            actions_per_chunk=self._actions_per_chunk,
            initial_normal=self._initial_normal,
            robot_body=self._robot_body,
            recovery_step=self._recovery_step,
            plant=self._plant,
            policy_weights=self.policy_weights,
            segmenter=self._segmenter,
            hidden_side=self._hidden_side,
        )
        monitor = CollisionMonitor((), scenario.active_obstacle, np.zeros(3))
        steps, success, stops, solve_ms, rotations, held = 0, False, 0, [], [], 0
        try:
            context = self.simulator.get_mutable_context()
            self.diagram.SetDefaultContext(context)
            reset_scene(self.scene, scenario)
            self.scene_system.AdoptScene(context)
            policy = self.diagram.GetSubsystemByName("policy")
            if hasattr(policy, "ResetEpisode"):  # e.g. a VLA's noise seed, hooks
                policy.ResetEpisode(context)
            obstacle_names = tuple(
                name for name in (scenario.active_obstacle, scenario.pedestal) if name
            )
            monitor = CollisionMonitor(
                obstacle_names,
                scenario.active_obstacle,
                self.scene.object_pose(scenario.active_obstacle).translation.copy(),
            )
            self._set_episode_obstacles(context, scenario, spare, obstacle_names)
            if self.spec.filtered:
                status_port = self.diagram.GetOutputPort("filter_status")
            self.simulator.Initialize()
            if on_start is not None:
                on_start(self.scene_system.SyncScene(context), context)
            for step in range(1, scenario.max_steps + 1):
                if self.spec.filtered:  # the filter's verdict on the action taken at this tick
                    status = status_port.Eval(context)
                    stops += status.emergency_stop
                    solve_ms.append(status.solve_time_s * 1e3)
                    rotations.append(self._added_rotation(context))
                    held += getattr(status, "certificate", "") in ("held_rotation", "no_recovery")
                self.simulator.AdvanceTo(step * CONTROL_PERIOD)
                scene = self.scene_system.SyncScene(context)  # the env after `step` steps
                steps = step
                contacts = scene.contacts()
                monitor.update(
                    step,
                    scene.object_pose(scenario.active_obstacle).translation,
                    [contact.object_name for contact in contacts],
                    [contact.robot_geom for contact in contacts],
                )
                if on_step is not None:
                    on_step(step, scene, context)
                if scene.success():
                    success = True
                    break
            error = ""
        except Exception as exception:  # noqa: BLE001 - an episode must not end the sweep
            error = f"{type(exception).__name__}: {exception}"
        return episode_result(
            **fields,
            success=success,
            monitor=monitor,
            steps=steps,
            emergency_stops=stops,
            filter_ms_median=float(np.median(solve_ms)) if solve_ms else float("nan"),
            wall_s=time.perf_counter() - start,
            error=error,
            added_rotations_rad=rotations,
            held_rotation_steps=held if self.spec.filtered else None,
        )

    def _added_rotation(self, context) -> float:
        """The rotation [rad] the filter adds to the policy's action at this tick."""
        policy = self.diagram.GetSubsystemByName("policy")
        cbf_filter = self.diagram.GetSubsystemByName("cbf_qp_filter")
        nominal = policy.GetOutputPort("action").Eval(policy.GetMyContextFromRoot(context))
        safe = cbf_filter.GetOutputPort("safe_action").Eval(
            cbf_filter.GetMyContextFromRoot(context)
        )
        scale = cbf_filter.qp.config.max_rotation
        return scale * added_rotation(safe[3:6], nominal[3:6])

    def _set_episode_obstacles(self, context, scenario, spare, obstacle_names) -> None:
        """What the method's obstacle source needs for this episode, in `context`."""
        if spare:
            spared = {
                "all": self.scene.movable_object_names,
                "task_objects": privileged_targets(scenario),
                "non_obstacles": tuple(
                    name for name in self.scene.movable_object_names if name not in obstacle_names
                ),
            }[spare]
            targets = self.diagram.GetSubsystemByName("tracked_obstacles")
            targets.SetExcluded(targets.GetMyMutableContextFromRoot(context), spared)
        if self.diagram.HasSubsystemNamed("ellipsoid_tracker"):
            tracker = self.diagram.GetSubsystemByName("ellipsoid_tracker")
            tracker.SetAbsentObjects(
                tracker.GetMyMutableContextFromRoot(context), scenario.parked_objects
            )
        for carrier in ("end_effector_shape", "robot_body"):
            if not self.diagram.HasSubsystemNamed(carrier):
                continue
            system = self.diagram.GetSubsystemByName(carrier)
            if carrier == "robot_body" and not system.carrying:
                continue
            system.SetCandidates(
                system.GetMyMutableContextFromRoot(context), (scenario.target_object,)
            )
        if self.spec.obstacles == "ground_truth_snapshot":
            snapshot = self.diagram.GetSubsystemByName("obstacles")
            snapshot.SetObstacles(
                snapshot.GetMyMutableContextFromRoot(context),
                (ground_truth_obstacle(self.scene, scenario.active_obstacle),),
            )
