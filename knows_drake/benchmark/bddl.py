"""The project's own benchmark task files: a standard LIBERO task plus obstacles and a pedestal.

For every task, the standard LIBERO BDDL (shipped with hf-libero) is rewritten with

- the suite's six obstacle models (``knows_drake.benchmark.obstacles``) appended to
  ``(:objects ...)`` and, where some level raises the obstacle, one pedestal;
- one parking region per added object, 10 m from the workspace, and an ``(:init ...)``
  placement into it, so that LIBERO's own reset puts them out of the way. Episode resets then
  move the active obstacle (and pedestal) into the workspace by writing the free-joint state.

Everything is appended after the original entries. LIBERO samples placements in ``(:init ...)``
order from one seeded RNG and places fixtures (whose poses are not part of the MuJoCo state) with
the same draws, so the original objects and fixtures get the draws they get in the standard task.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from knows_drake.benchmark.obstacles import (
    ObstacleModel,
    PedestalModel,
    benchmark_cache_dir,
    write_text_atomically,
)
from knows_drake.benchmark.safelibero_original import BddlProblem, parse_bddl
from knows_drake.sim.libero_setup import task_bddl_file

__all__ = [
    "PARKING_REGION_PREFIX",
    "WORKSPACE_CATEGORIES",
    "BenchmarkTaskFile",
    "benchmark_bddl_text",
    "parking_position",
    "section_bounds",
    "workspace_fixture",
    "write_benchmark_bddl",
]

PARKING_REGION_PREFIX = "kd_parking_"

# Fixture categories that are the workspace surface of a LIBERO problem (the region target of
# table placements); see libero.libero.envs.regions.REGION_SAMPLERS.
WORKSPACE_CATEGORIES = frozenset(
    {"table", "floor", "living_room_table", "kitchen_table", "study_table", "coffee_table"}
)

# Parking: region i is a 0.4 m square centred PARKING_X_M in front of the workspace origin and
# PARKING_Y0_M + i * PARKING_DY_M to the side: out of every camera's view (they look towards -x).
PARKING_X_M = 10.0
PARKING_Y0_M = -3.0
PARKING_DY_M = 1.2
_PARKING_HALF_M = 0.2


def parking_position(index: int) -> tuple[float, float]:
    """Centre (x, y) of parking region ``index``, relative to the workspace origin (metres)."""
    return PARKING_X_M, PARKING_Y0_M + index * PARKING_DY_M


@dataclass(frozen=True)
class BenchmarkTaskFile:
    """A generated task file and what it adds to the standard task."""

    path: Path
    libero_suite: str  # e.g. "libero_spatial"
    task_name: str  # LIBERO task name (the standard BDDL's stem)
    workspace: str  # the fixture that is the workspace surface, e.g. "main_table"
    obstacle_names: tuple[str, ...]  # BDDL instance names, (:objects ...) order
    obstacle_types: tuple[str, ...]  # e.g. "moka_pot", same order
    pedestal: str | None  # BDDL instance name of the pedestal, if the file has one
    standard_objects: tuple[str, ...]  # the standard task's free objects, in order


def workspace_fixture(problem: BddlProblem) -> str:
    """The problem's workspace fixture name (e.g. ``main_table``, ``floor``)."""
    names = [f.name for f in problem.fixtures if f.category in WORKSPACE_CATEGORIES]
    if len(names) != 1:
        raise ValueError(
            f"expected one workspace fixture (category in {sorted(WORKSPACE_CATEGORIES)}), "
            f"found {names}"
        )
    return names[0]


def section_bounds(text: str, section: str) -> tuple[int, int]:
    """(start of ``(<section>``, index of its closing parenthesis), comments skipped."""
    match = re.search(r"\(\s*" + re.escape(section) + r"\b", text)
    if match is None:
        raise ValueError(f"BDDL has no ({section} ...) section")
    depth, index = 0, match.start()
    while index < len(text):
        char = text[index]
        if char == ";":  # comment to end of line
            newline = text.find("\n", index)
            index = len(text) if newline < 0 else newline
            continue
        if char == "(":
            depth += 1
        elif char == ")":
            depth -= 1
            if depth == 0:
                return match.start(), index
        index += 1
    raise ValueError(f"BDDL section ({section} ...) is not closed")


def _append_to_section(text: str, section: str, lines: list[str], indent: str) -> str:
    _, close = section_bounds(text, section)
    # Keep the closing parenthesis on its own line, after the appended entries.
    head = text[:close].rstrip()
    body = "".join(f"\n{indent}{line}" for line in lines)
    return f"{head}\n{indent}; added by knows-drake{body}\n  {text[close:]}"


def benchmark_bddl_text(
    standard_text: str,
    problem: BddlProblem,
    obstacles: tuple[ObstacleModel, ...],
    pedestal: PedestalModel | None,
) -> str:
    """The standard task's BDDL with obstacles, pedestal and their parking regions added."""
    workspace = workspace_fixture(problem)
    added: list[tuple[str, str]] = [(m.instance_name, m.category) for m in obstacles]
    if pedestal is not None:
        added.append((pedestal.instance_name, pedestal.category))
    taken = set(problem.object_names) | {f.name for f in problem.fixtures}
    clashes = sorted(taken & {name for name, _ in added})
    if clashes:
        raise ValueError(f"the standard task already has objects named {clashes}")
    regions, objects, init = [], [], []
    for index, (name, category) in enumerate(added):
        x, y = parking_position(index)
        region = f"{PARKING_REGION_PREFIX}{index}"
        ranges = (
            x - _PARKING_HALF_M,
            y - _PARKING_HALF_M,
            x + _PARKING_HALF_M,
            y + _PARKING_HALF_M,
        )
        regions.append(
            f"({region} (:target {workspace}) (:ranges (({' '.join(f'{v:g}' for v in ranges)}))))"
        )
        objects.append(f"{name} - {category}")
        init.append(f"(On {name} {workspace}_{region})")
    text = _append_to_section(standard_text, ":regions", regions, "    ")
    text = _append_to_section(text, ":objects", objects, "    ")
    return _append_to_section(text, ":init", init, "    ")


def write_benchmark_bddl(
    libero_suite: str,
    task_name: str,
    obstacles: tuple[ObstacleModel, ...],
    pedestal: PedestalModel | None,
    *,
    cache_dir: Path | None = None,
) -> BenchmarkTaskFile:
    """Generate (or reuse) our task file for a standard LIBERO task; return where it is."""
    source = task_bddl_file(libero_suite, task_name)
    problem = parse_bddl(source)
    text = benchmark_bddl_text(source.read_text(), problem, obstacles, pedestal)
    cache_dir = benchmark_cache_dir() if cache_dir is None else Path(cache_dir)
    ped_tag = "" if pedestal is None else f"+{pedestal.name}"
    path = cache_dir / "bddl" / libero_suite / f"{task_name}{ped_tag}.bddl"
    write_text_atomically(path, text)
    return BenchmarkTaskFile(
        path=path,
        libero_suite=libero_suite,
        task_name=task_name,
        workspace=workspace_fixture(problem),
        obstacle_names=tuple(m.instance_name for m in obstacles),
        obstacle_types=tuple(m.obstacle_type for m in obstacles),
        pedestal=None if pedestal is None else pedestal.instance_name,
        standard_objects=problem.object_names,
    )
