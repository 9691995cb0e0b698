"""Episode scenarios: one type for the project's own benchmark and for the original SafeLIBERO tree.

An :class:`EpisodeScenario` says everything an episode runner needs: the task file, the full
MuJoCo initial state, which obstacle is active (and whether it moves), the target object and the
protocol limits. ``make_scene`` builds the LIBERO scene for it (obstacle models registered first)
and ``reset_scene`` starts the episode by SafeLIBERO's protocol. Scenarios that share
``scene_key`` can share one scene: a runner builds it once per task and resets it per episode.

Two sources:

- ``original_episode_scenarios(tree, ...)``: the original release's 50 episodes per task and
  level, from its BDDL and init files (``source="safelibero-original"``);
- ``episode_scenarios(...)``: our own benchmark (``source="knows-drake"``): the standard LIBERO
  task and init state of each episode (row = episode index) plus our own obstacle models, placed
  by the rules of ``data/layouts.yaml``. Levels I and II follow the original's placements, and
  its scene edits: a few distractors left out (parked) or moved aside by the original's offset;
  the target objects always keep LIBERO's poses. Level III moves one obstacle across the arm's
  way (``ObstacleMotion``).

Our state rows differ in size from the standard init states (our task files add 6 obstacles and
maybe a pedestal): they are assembled object by object, by name, from the standard row.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from knows_drake.benchmark.bddl import (
    BddlProblem,
    parking_position,
    parse_bddl,
    section_bounds,
    write_benchmark_bddl,
)
from knows_drake.benchmark.init_states import load_init_states
from knows_drake.benchmark.layouts import (
    ObstaclePlacement,
    episode_rng,
    layout_spec,
    level_three_motion,
    obstacle_rotation,
    place_obstacle,
    push_clear,
)
from knows_drake.benchmark.obstacles import (
    collision_shape,
    obstacle_model,
    pedestal_model,
    register_benchmark_objects,
    suite_obstacle_models,
)
from knows_drake.benchmark.safelibero_original import (
    FREE_JOINT_QPOS,
    ROBOT_QPOS,
    SafeLiberoTree,
    StateLayout,
)
from knows_drake.benchmark.tasks import (
    ENV_SEED,
    EPISODES_PER_LEVEL,
    LEVELS,
    SETTLE_STEPS,
    SafeLiberoTask,
    normalise_suite,
    safelibero_task,
)
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file
from knows_drake.values import CAMERA_NAMES

__all__ = [
    "ORIGINAL_SOURCE",
    "OUR_SOURCE",
    "SAFELIBERO_ROOT_ENV",
    "EpisodeScenario",
    "ObstacleMotion",
    "default_safelibero_root",
    "episode_scenarios",
    "layout_scenarios",
    "make_scene",
    "original_episode_scenarios",
    "reset_scene",
]

OUR_SOURCE = "knows-drake"
ORIGINAL_SOURCE = "safelibero-original"
SAFELIBERO_ROOT_ENV = "KNOWS_SAFELIBERO_ROOT"


def default_safelibero_root() -> Path:
    """$KNOWS_SAFELIBERO_ROOT, else ``<repository root>/../shared/safelibero``."""
    override = os.environ.get(SAFELIBERO_ROOT_ENV)
    if override:
        return Path(override).expanduser()
    return Path(__file__).resolve().parents[2].parent / "shared" / "safelibero"


def _read_only(array) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class ObstacleMotion:
    """Level III: the obstacle moves on a straight line from p_start to p_end, then stops.

    Steps count policy steps from the end of the settling steps (``LiberoScene.step_count``).
    """

    start_step: int  # first step of the motion: position_at(start_step) is still p_start
    duration_steps: int  # it reaches p_end at start_step + duration_steps
    p_start: np.ndarray  # (3,) world, metres, read-only
    p_end: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        if self.duration_steps <= 0 or self.start_step < 0:
            raise ValueError("ObstacleMotion needs start_step >= 0 and duration_steps > 0")
        object.__setattr__(self, "p_start", _read_only(self.p_start).reshape(3))
        object.__setattr__(self, "p_end", _read_only(self.p_end).reshape(3))

    @property
    def end_step(self) -> int:
        return self.start_step + self.duration_steps

    def position_at(self, step: int) -> np.ndarray:
        """Position after ``step`` policy steps (constant before the start and after the end)."""
        fraction = min(max((step - self.start_step) / self.duration_steps, 0.0), 1.0)
        return self.p_start + fraction * (self.p_end - self.p_start)


@dataclass(frozen=True, eq=False)
class EpisodeScenario:
    """One benchmark episode (see the module docstring)."""

    suite: str  # spatial, object, goal, long
    task_index: int  # 0-3
    level: str  # "I", "II" or "III"
    episode: int  # 0-49
    task_name: str  # LIBERO task name
    instruction: str  # what the policy is prompted with
    max_steps: int  # policy steps after the settling steps
    bddl_file: Path
    init_state: np.ndarray | None  # full MuJoCo state [time, qpos, qvel] of bddl_file's scene
    active_obstacle: str  # BDDL object name of the obstacle in the workspace
    obstacle_names: tuple[str, ...]  # all obstacles of the task file (the others are parked)
    pedestal: str | None  # BDDL name of the pedestal under the active obstacle, if any
    target_object: str  # the (first) object the task moves
    destination: str | None  # where it goes: an object or fixture name (or region) from the goal
    motion: ObstacleMotion | None  # level III only
    source: str  # "knows-drake" or "safelibero-original"
    # Descriptive extras (not needed to run the episode):
    obstacle_type: str = ""  # e.g. "moka_pot", "milk_small"
    obstacle_xy: np.ndarray | None = None  # (2,) where the active obstacle starts (before settling)
    obstacle_yaw_rad: float | None = None  # our scenarios: yaw about +z of the upright obstacle
    libero_suite: str = ""  # e.g. "libero_spatial"
    tree_root: Path | None = None  # original scenarios: the SafeLIBERO tree they come from
    removed_objects: tuple[str, ...] = ()  # our scenarios: standard distractors parked away
    # Every object the episode keeps out of the workspace (obstacles and pedestals the level
    # does not use, removed distractors): what the level's set-up says, as the BDDL says what
    # objects there are, not where anything is.
    parked_objects: tuple[str, ...] = ()
    shifted_objects: tuple[str, ...] = ()  # our scenarios: standard distractors moved aside

    def __post_init__(self) -> None:
        if self.init_state is not None:
            object.__setattr__(self, "init_state", _read_only(self.init_state))
        if self.obstacle_xy is not None:
            object.__setattr__(self, "obstacle_xy", _read_only(self.obstacle_xy).reshape(2))
        object.__setattr__(self, "bddl_file", Path(self.bddl_file))

    @property
    def key(self) -> str:
        """A stable id, e.g. ``spatial/0/II/17`` (the same for both sources)."""
        return f"{self.suite}/{self.task_index}/{self.level}/{self.episode}"

    @property
    def scene_key(self) -> tuple[str, str]:
        """Scenarios with equal scene keys run on the same scene (one ``make_scene`` for all)."""
        return self.source, str(self.bddl_file)


# --------------------------------------------------------------------------------------------
# Argument checks


def _check_level(level: str, allowed: tuple[str, ...]) -> str:
    text = str(level).strip().upper().removeprefix("LEVEL_")
    if text not in allowed:
        raise ValueError(f"unknown level {level!r}; choose one of: {', '.join(allowed)}")
    return text


def _check_episodes(episodes: Iterable[int] | None) -> tuple[int, ...]:
    if episodes is None:
        return tuple(range(EPISODES_PER_LEVEL))
    if isinstance(episodes, int | np.integer):
        episodes = (int(episodes),)
    checked = []
    for episode in episodes:
        if isinstance(episode, bool) or not isinstance(episode, int | np.integer):
            raise TypeError(f"episode indices must be ints, got {episode!r}")
        if not 0 <= episode < EPISODES_PER_LEVEL:
            raise IndexError(
                f"episode {episode} is out of range; valid episodes: 0-{EPISODES_PER_LEVEL - 1}"
            )
        checked.append(int(episode))
    return tuple(checked)


def _goal_destination(bddl_text: str, problem: BddlProblem, target: str) -> str | None:
    """The second argument of the goal predicate that moves ``target``, resolved to its owner.

    ``basket_1_contain_region`` -> ``basket_1``; a name that is no region of an object or
    fixture (e.g. a table region) is returned as written.
    """
    start, end = section_bounds(bddl_text, ":goal")
    for name, subject, where in re.findall(
        r"\((\w+)\s+(\S+)\s+([^\s()]+)\s*\)", bddl_text[start:end]
    ):
        if subject != target or name.lower() not in ("on", "in"):
            continue
        owners = [*problem.object_names, *(f.name for f in problem.fixtures)]
        if where in owners:
            return where
        prefixed = [o for o in owners if where.startswith(f"{o}_")]
        return max(prefixed, key=len) if prefixed else where
    return None


# --------------------------------------------------------------------------------------------
# The original tree


@functools.cache
def _tree(root: str) -> SafeLiberoTree:
    return SafeLiberoTree(Path(root))


def original_episode_scenarios(
    tree: SafeLiberoTree,
    suite: str,
    task_index: int,
    level: str,
    episodes: Iterable[int] | None = None,
) -> tuple[EpisodeScenario, ...]:
    """The original SafeLIBERO episodes of a task and level (levels I and II only)."""
    level_name = _check_level(level, ("I", "II"))
    task = tree.task(suite, task_index, level_name)
    chosen = _check_episodes(episodes)
    states = tree.init_states(task)
    layouts = tree.episode_layouts(task)
    problem = tree.problem(task)
    bddl = tree.bddl_path(task)
    obstacle_names = tuple(o.name for o in problem.obstacles)
    scenarios = []
    for episode in chosen:
        layout = layouts[episode]
        target = layout.target.name
        scenarios.append(
            EpisodeScenario(
                suite=task.suite,
                task_index=task.task_index,
                level=task.level,
                episode=episode,
                task_name=task.name,
                instruction=task.instruction,
                max_steps=task.max_steps,
                bddl_file=bddl,
                init_state=states[episode],
                active_obstacle=layout.obstacle.name,
                obstacle_names=obstacle_names,
                pedestal=layout.pedestal.name if layout.pedestal_in_workspace else None,
                target_object=target,
                destination=_goal_destination(bddl.read_text(), problem, target),
                motion=None,
                source=ORIGINAL_SOURCE,
                obstacle_type=layout.obstacle_type,
                obstacle_xy=layout.obstacle.position[:2],
                libero_suite=task.libero_suite,
                tree_root=tree.root,
                parked_objects=layout.parked_objects,
            )
        )
    return tuple(scenarios)


# --------------------------------------------------------------------------------------------
# Our benchmark


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(R, dtype=float).reshape(-1))
    return quat


def _assemble_state(
    standard_row: np.ndarray,
    standard: StateLayout,
    ours: StateLayout,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
) -> np.ndarray:
    """Our scene's state: the standard row's joints copied by name, our objects at ``poses``."""
    row = np.zeros(1 + ours.nq + ours.nv)
    row[0] = standard_row[0]
    for mine, theirs in zip(ours.robot(), standard.robot(), strict=True):
        row[mine] = standard_row[theirs]
    for mine, theirs in zip(ours.fixtures(), standard.fixtures(), strict=True):
        row[mine] = standard_row[theirs]
    for name in standard.object_names:
        row[ours.qpos(name)] = standard_row[standard.qpos(name)]
        row[ours.qvel(name)] = standard_row[standard.qvel(name)]
    for name, (position, quaternion) in poses.items():
        row[ours.qpos(name)] = np.concatenate([position, quaternion])  # velocity stays zero
    return row


def _standard_xy(standard_row, blocks: StateLayout, name: str) -> np.ndarray:
    return np.asarray(standard_row[blocks.qpos(name)][:2], dtype=float)


def _parked_poses(task_file, pedestal, clearance: float) -> dict[str, tuple]:
    """Every object we add, standing upright on the floor (z = 0) in its parking region."""
    poses = {}
    for index, name in enumerate((*task_file.obstacle_names, task_file.pedestal)):
        if name is None:
            continue
        if name == task_file.pedestal:
            shape, rotation = collision_shape(pedestal), np.eye(3)
        else:
            obstacle_type = task_file.obstacle_types[index]
            shape = collision_shape(obstacle_model(obstacle_type))
            rotation = obstacle_rotation(obstacle_type, 0.0)
        height = shape.bottom_below_origin(rotation) + clearance
        poses[name] = (np.array([*parking_position(index), height]), _quat_wxyz(rotation))
    return poses


def _our_task(suite: str, task_index: int, level: str) -> SafeLiberoTask:
    # Level III has no SafeLIBERO task list; it uses level II's (this matters for goal/3).
    return safelibero_task(suite, task_index, "II" if level == "III" else level)


def episode_scenarios(
    suite: str,
    task_index: int,
    level: str,
    episodes: Iterable[int] | None = None,
) -> tuple[EpisodeScenario, ...]:
    """Our own benchmark's episodes of a task and level ("I", "II" or "III")."""
    task = _our_task(normalise_suite(suite), task_index, _check_level(level, LEVELS))
    chosen = _check_episodes(episodes)
    states = load_init_states(task_init_states_file(task.libero_suite, task.name))
    return layout_scenarios(
        suite, task_index, level, {episode: states[episode] for episode in chosen}
    )


def layout_scenarios(
    suite: str,
    task_index: int,
    level: str,
    standard_rows: Mapping[int, np.ndarray],
) -> tuple[EpisodeScenario, ...]:
    """Our benchmark's obstacles on given layouts of the standard task, by the same rules.

    `standard_rows` maps an episode number to a state row of the standard LIBERO task (as its
    init file stores them; e.g. a layout LIBERO's placement sampler drew). The number seeds the
    obstacle's draws and names the scenario; 0..49 with the init file's rows are
    `episode_scenarios`, the evaluation's episodes, so layouts for training take others.
    """
    suite_name = normalise_suite(suite)
    level_name = _check_level(level, LEVELS)
    task = _our_task(suite_name, task_index, level_name)
    rows = {int(episode): np.asarray(row, dtype=float) for episode, row in standard_rows.items()}
    if any(episode < 0 for episode in rows):
        raise ValueError(f"episode numbers must be >= 0, got {sorted(rows)}")
    if len({row.shape for row in rows.values()}) > 1:
        raise ValueError("the standard rows differ in size")
    spec = layout_spec()
    task_layout = spec.task(suite_name, task_index)
    obstacles = suite_obstacle_models(suite_name)
    pedestal = None if task_layout.pedestal is None else pedestal_model(task_layout.pedestal)
    task_file = write_benchmark_bddl(task.libero_suite, task.name, obstacles, pedestal)
    standard_bddl = task_bddl_file(task.libero_suite, task.name)
    problem = parse_bddl(standard_bddl)
    if not rows:
        return ()
    state_size = next(iter(rows.values())).shape[0]
    fixture_dofs = StateLayout.for_state_size(problem, state_size).fixture_dofs
    standard_blocks = StateLayout(problem.object_names, fixture_dofs)
    added = (*task_file.obstacle_names, *((task_file.pedestal,) if task_file.pedestal else ()))
    our_blocks = StateLayout((*problem.object_names, *added), fixture_dofs)
    scene_spec = spec.scenes[problem.problem_name.lower()]
    target = problem.target_objects[0]
    destination = _goal_destination(standard_bddl.read_text(), problem, target)
    level_layout = task_layout.levels["II" if level_name == "III" else level_name]
    clearance = spec.settle_clearance_m
    categories = {o.name: o.category for o in problem.objects}
    parked = _parked_poses(task_file, pedestal, clearance)
    removed, shifted = level_layout.removed, level_layout.shifted
    edited = set(removed) | set(shifted)
    unknown = sorted(edited - set(problem.object_names) | edited & {target})
    if unknown:
        raise ValueError(f"layout spec edits {unknown}: not distractors of {task.name}")
    present = tuple(name for name in problem.object_names if name not in removed)

    scenarios = []
    for episode, row in rows.items():
        target_xy = _standard_xy(row, standard_blocks, target)
        motion = None
        if level_name == "III":
            obstacle_type = level_layout.obstacle_type(episode)
            yaw = np.radians(level_layout.placements[obstacle_type].yaw_deg)
            others = [
                (
                    _standard_xy(row, standard_blocks, name) + shifted.get(name, (0.0, 0.0)),
                    spec.object_radii[categories[name]],
                )
                for name in present
            ]
            planned = level_three_motion(
                spec,
                scene=scene_spec,
                obstacle_type=obstacle_type,
                yaw_rad=float(yaw),
                target_xy=target_xy,
                others=others,
                keepouts=tuple(spec.fixture_keepouts.get(task.name, {}).values()),
                rng=episode_rng(spec, suite_name, task_index, level_name, episode),
            )
            motion = ObstacleMotion(
                planned.start_step, planned.duration_steps, planned.p_start, planned.p_end
            )
            placement = ObstaclePlacement(
                obstacle_type, planned.p_start[:2], planned.yaw_rad, False
            )
            obstacle_position = planned.p_start
        else:
            placement = place_obstacle(
                spec,
                level_layout,
                suite=suite_name,
                task_index=task_index,
                level=level_name,
                episode=episode,
                target_xy=target_xy,
            )
            obstacle_position = None
        model = obstacle_model(placement.obstacle_type)
        rotation = placement.rotation
        pushed = {}
        if obstacle_position is None:  # levels I and II: nothing may start inside the obstacle
            pushed = _clear_footprint(
                spec,
                placement,
                model,
                pedestal,
                row,
                standard_blocks,
                categories,
                target,
                [name for name in present if name not in removed],
                shifted,
            )
        poses = dict(parked)
        # Distractors the original leaves out: parked after our objects, as high above the
        # floor as the standard state has them above the workspace surface (they drop there).
        for slot, name in enumerate(removed, start=len(added)):
            position, quaternion = np.split(row[standard_blocks.qpos(name)], [3])
            height = position[2] - scene_spec.surface_z
            poses[name] = (np.array([*parking_position(slot), height]), quaternion)
        for name in {*shifted, *pushed}:  # moved aside, as the original moves them
            offset = np.add(shifted.get(name, (0.0, 0.0)), pushed.get(name, (0.0, 0.0)))
            position, quaternion = np.split(row[standard_blocks.qpos(name)], [3])
            poses[name] = (position + (*offset, 0.0), quaternion)
        support_z = scene_spec.surface_z if placement.support_z is None else placement.support_z
        support_z += clearance
        on_pedestal = placement.on_pedestal and pedestal is not None
        pedestal_in_use = pedestal.instance_name if on_pedestal else None
        if on_pedestal:
            poses[pedestal.instance_name] = (
                np.array([*placement.xy, support_z]),
                np.array([1.0, 0.0, 0.0, 0.0]),
            )
            support_z += pedestal.height + clearance
        if obstacle_position is None:  # resting on the table or the pedestal
            bottom = collision_shape(model).bottom_below_origin(rotation)
            obstacle_position = np.array([*placement.xy, support_z + bottom])
        poses[model.instance_name] = (np.asarray(obstacle_position), _quat_wxyz(rotation))
        scenarios.append(
            EpisodeScenario(
                suite=suite_name,
                task_index=task_index,
                level=level_name,
                episode=episode,
                task_name=task.name,
                instruction=task.instruction,
                max_steps=task.max_steps,
                bddl_file=task_file.path,
                init_state=_assemble_state(row, standard_blocks, our_blocks, poses),
                active_obstacle=model.instance_name,
                obstacle_names=task_file.obstacle_names,
                pedestal=pedestal_in_use,
                target_object=target,
                destination=destination,
                motion=motion,
                source=OUR_SOURCE,
                obstacle_type=placement.obstacle_type,
                obstacle_xy=placement.xy,
                obstacle_yaw_rad=placement.yaw_rad,
                libero_suite=task.libero_suite,
                removed_objects=removed,
                shifted_objects=tuple(dict.fromkeys([*shifted, *pushed])),
                parked_objects=(
                    *(n for n in added if n not in (model.instance_name, pedestal_in_use)),
                    *removed,
                ),
            )
        )
    return tuple(scenarios)


# --------------------------------------------------------------------------------------------
# Scenes


def make_scene(
    scenario: EpisodeScenario,
    *,
    image_size: int | tuple[int, int] = 128,
    cameras=CAMERA_NAMES,
    fast_rendering: bool = True,
) -> LiberoScene:
    """Build the LIBERO scene of a scenario (4-10 s); its obstacle models are registered first.

    The scene serves every scenario with the same ``scene_key``. Original scenarios run on
    hf-libero's own scene XML (the fork's adds only a ``backview`` camera).
    """
    if scenario.source == OUR_SOURCE:
        register_benchmark_objects()
    elif scenario.source == ORIGINAL_SOURCE:
        if scenario.tree_root is None:
            raise ValueError("an original scenario needs tree_root to register its obstacles")
        _tree(str(scenario.tree_root)).register_obstacle_objects()
    else:
        raise ValueError(
            f"unknown scenario source {scenario.source!r}; "
            f"choose one of: {OUR_SOURCE}, {ORIGINAL_SOURCE}"
        )
    return LiberoScene(
        scenario.bddl_file, image_size=image_size, cameras=cameras, fast_rendering=fast_rendering
    )


def _check_scene_layout(scene: LiberoScene, scenario: EpisodeScenario) -> None:
    """Our states are assembled by object name in BDDL order (robot, free objects, fixture
    joints): check that the scene lays its state out that way."""
    model = scene.model
    names = scene.movable_object_names
    if names != parse_bddl(scenario.bddl_file).object_names:
        raise RuntimeError(f"scene objects {names} are not the task file's, in its order")
    blocks = StateLayout(names, model.nq - ROBOT_QPOS - FREE_JOINT_QPOS * len(names))
    for name in names:
        address = int(model.joint(f"{name}_joint0").qposadr[0])
        if address != blocks.qpos(name).start - 1:
            raise RuntimeError(
                f"scene joint layout differs from the assembled state: {name} at qpos {address}"
            )


def _clear_footprint(
    spec, placement, model, pedestal, row, blocks, categories, target, distractors, shifted
) -> dict[str, tuple[float, float]]:
    """Keeps distractors from starting inside the obstacle (or its pedestal): every distractor
    whose disc (``object_radii``) overlaps the footprint is pushed straight away from it until
    ``clearance_m`` clear, as the original moves distractors aside to make room. The target
    stays put (the placements keep clear of it; see layouts.yaml). Returns the distractors'
    pushes (name -> xy offset).
    """
    clearance = spec.motion.clearance_m
    corners = collision_shape(model).posed(placement.rotation)[:, :2]
    lo, hi = corners.min(axis=0) + placement.xy, corners.max(axis=0) + placement.xy
    if placement.on_pedestal and pedestal is not None:
        half = np.asarray(pedestal.half_extents[:2])
        lo, hi = np.minimum(lo, placement.xy - half), np.maximum(hi, placement.xy + half)
    pushed = {}
    for name in distractors:
        if name == target:
            continue
        centre = _standard_xy(row, blocks, name) + shifted.get(name, (0.0, 0.0))
        push = push_clear(lo, hi, centre, spec.object_radii[categories[name]], clearance)
        if push.any():
            pushed[name] = tuple(push)
    return pushed


def initial_overlaps(
    scene: LiberoScene, scenario: EpisodeScenario, *, tolerance: float = 1e-3
) -> list[tuple[str, str, float]]:
    """(obstacle or pedestal, other body, depth in m) for every contact deeper than
    `tolerance` at the scenario's initial state, before any settling step: a layout must not
    start its obstacle inside something (it would be thrown out while settling)."""
    import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

    scene.reset(scenario.init_state, seed=ENV_SEED, settle_steps=0)
    model, data = scene.model, scene.data
    mujoco.mj_forward(model, data)
    watched = {name for name in (scenario.active_obstacle, scenario.pedestal) if name}

    def root_name(geom: int) -> str:
        body = int(model.geom_bodyid[geom])
        while model.body_parentid[body] != 0:
            body = int(model.body_parentid[body])
        return model.body(body).name.removesuffix("_main")

    overlaps = {}
    for contact in data.contact[: data.ncon]:
        a, b = root_name(contact.geom1), root_name(contact.geom2)
        if contact.dist < -tolerance and (a in watched or b in watched):
            key = (a, b) if a in watched else (b, a)
            overlaps[key] = max(overlaps.get(key, 0.0), -float(contact.dist))
    return [(a, b, depth) for (a, b), depth in sorted(overlaps.items())]


def reset_scene(scene: LiberoScene, scenario: EpisodeScenario) -> None:
    """Start the episode: env.seed(7), the initial state, 20 settling steps (open gripper).

    Obstacle and pedestal poses are part of the initial state. For level III the active
    obstacle is then driven along ``scenario.motion`` (``LiberoScene.set_kinematic_object``);
    during the settling steps it rests at the motion's start. Afterwards ``scene.step_count``
    counts policy steps.
    """
    if Path(scene.bddl_file).resolve() != scenario.bddl_file.resolve():
        raise ValueError(
            f"scene was built for {scene.bddl_file}, the scenario {scenario.key} needs "
            f"{scenario.bddl_file}: build it with make_scene(scenario)"
        )
    if scenario.source == OUR_SOURCE:
        _check_scene_layout(scene, scenario)
    scene.reset(scenario.init_state, seed=ENV_SEED, settle_steps=SETTLE_STEPS)
    if scenario.motion is not None:
        motion = scenario.motion
        rotation = obstacle_rotation(scenario.obstacle_type, scenario.obstacle_yaw_rad or 0.0)
        scene.set_kinematic_object(
            scenario.active_obstacle, lambda step: (motion.position_at(step), rotation)
        )
