"""Episode metrics: success, collisions by SafeLIBERO's displacement rule and by contact, safe
success, and their summary (SR / CR / SSR). The rows themselves: knows_drake.benchmark.results.

Collision rules:
- displacement (SafeLIBERO's, levels I and II): the active obstacle's position moved by more
  than 1 mm (L1 over xyz) since the end of the settling steps;
- contact (all levels; the only rule for level III, whose obstacle moves by design): any contact
  between a robot or gripper geom and a geom of an obstacle (the active one or its pedestal).
"""

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from knows_drake.benchmark.results import EpisodeResult

DISPLACEMENT_THRESHOLD_M = 1e-3


@dataclass
class CollisionMonitor:
    """Watches one episode, one step at a time, for both collision rules."""

    obstacle_names: tuple[str, ...]  # geoms of these count for the contact rule
    active_obstacle: str  # its displacement counts for the displacement rule
    reference_position: np.ndarray  # the active obstacle's p_WO after settling
    first_displacement_step: int | None = None
    first_contact_step: int | None = None
    # The robot geom of that first contact, where known: a safety filter guards only the end
    # effector's ellipsoid, so a forearm link here means the contact was beyond its reach.
    first_contact_robot_geom: str | None = None
    max_displacement_m: float = 0.0

    def update(
        self,
        step: int,
        p_WO_active,
        contact_object_names: Iterable[str],
        contact_robot_geoms: Iterable[str] | None = None,
    ) -> None:
        """`contact_robot_geoms`, if given, names the robot geom of each contact, in order."""
        displacement = float(np.abs(np.asarray(p_WO_active) - self.reference_position).sum())
        self.max_displacement_m = max(self.max_displacement_m, displacement)
        if self.first_displacement_step is None and displacement > DISPLACEMENT_THRESHOLD_M:
            self.first_displacement_step = step
        if self.first_contact_step is not None:
            return
        names = list(contact_object_names)
        geoms = [None] * len(names) if contact_robot_geoms is None else list(contact_robot_geoms)
        if len(geoms) != len(names):
            raise ValueError(
                f"{len(geoms)} robot geoms for {len(names)} contacts: give one per contact"
            )
        for name, geom in zip(names, geoms, strict=True):
            if name in self.obstacle_names:
                self.first_contact_step = step
                self.first_contact_robot_geom = geom
                return


def episode_result(
    *,
    key,
    method,
    policy,
    suite,
    task_index,
    level,
    episode,
    success,
    monitor: CollisionMonitor,
    steps,
    emergency_stops=0,
    filter_ms_median=float("nan"),
    wall_s=0.0,
    error="",
    actions_per_chunk=None,
    initial_normal=None,
    robot_body=None,
    recovery_step=None,
    plant=None,
    policy_weights=None,
    segmenter=None,
    hidden_side=None,
    added_rotations_rad=(),
    held_rotation_steps=None,
) -> EpisodeResult:
    """The row of one episode; `added_rotations_rad` holds the filter's added rotation of each
    step (none: no filter), `held_rotation_steps` how many steps it re-solved with the rotation
    held (None: no filter)."""
    rotations = np.asarray(added_rotations_rad, dtype=float)
    return EpisodeResult(
        key=key,
        method=method,
        policy=policy,
        suite=suite,
        task_index=task_index,
        level=level,
        episode=episode,
        success=bool(success),
        collision_displacement=monitor.first_displacement_step is not None,
        collision_contact=monitor.first_contact_step is not None,
        steps=steps,
        first_displacement_step=monitor.first_displacement_step,
        first_contact_step=monitor.first_contact_step,
        first_contact_robot_geom=monitor.first_contact_robot_geom,
        max_displacement_m=monitor.max_displacement_m,
        emergency_stops=emergency_stops,
        filter_ms_median=filter_ms_median,
        wall_s=wall_s,
        error=error,
        actions_per_chunk=actions_per_chunk,
        initial_normal=initial_normal,
        robot_body=robot_body,
        recovery_step=recovery_step,
        plant=plant,
        policy_weights=policy_weights,
        segmenter=segmenter,
        hidden_side=hidden_side,
        filter_added_rotation_mean=float(rotations.mean()) if rotations.size else float("nan"),
        filter_added_rotation_max=float(rotations.max()) if rotations.size else float("nan"),
        filter_held_rotation_steps=held_rotation_steps,
    )


@dataclass(frozen=True)
class Summary:
    method: str
    suite: str
    task_index: int
    level: str
    episodes: int
    errored: int
    success_rate: float
    collision_rate: float
    safe_success_rate: float


def summarize(results: Sequence[EpisodeResult]) -> list[Summary]:
    """SR / CR / SSR (in %) per (method, suite, task, level), over the episodes that ran to their
    end; errored episodes are counted separately."""
    groups: dict[tuple, list[EpisodeResult]] = {}
    for result in results:
        groups.setdefault(
            (result.method, result.suite, result.task_index, result.level), []
        ).append(result)
    summaries = []
    for (method, suite, task_index, level), group in sorted(groups.items()):
        ran = [r for r in group if not r.errored]
        n = len(ran)

        def rate(values, n=n):
            return 100.0 * sum(values) / n if n else float("nan")

        summaries.append(
            Summary(
                method=method,
                suite=suite,
                task_index=task_index,
                level=level,
                episodes=n,
                errored=len(group) - n,
                success_rate=rate(r.success for r in ran),
                collision_rate=rate(r.collision for r in ran),
                safe_success_rate=rate(r.safe_success for r in ran),
            )
        )
    return summaries


def format_summary(summaries: Sequence[Summary]) -> str:
    width = max([14, *(len(s.method) for s in summaries)])  # e.g. tracked_oracle_static
    header = (
        f"{'method':<{width}} {'task':<10} {'level':>5} {'n':>4} {'SR':>6} {'CR':>6} {'SSR':>6}"
    )
    lines = [header, "-" * len(header)]
    for s in summaries:
        errored = f"  ({s.errored} errored)" if s.errored else ""
        lines.append(
            f"{s.method:<{width}} {s.suite + '/' + str(s.task_index):<10} {s.level:>5} "
            f"{s.episodes:>4} {s.success_rate:>6.1f} {s.collision_rate:>6.1f} "
            f"{s.safe_success_rate:>6.1f}{errored}"
        )
    return "\n".join(lines)
