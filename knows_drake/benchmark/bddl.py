"""BDDL, LIBERO's task-file language: read and written here, nowhere else.

Reading: :func:`tokenise_sexpr` (nested word lists, as LIBERO's scanner builds them),
:func:`parse_bddl` (a file's :class:`BddlProblem`: objects by category, fixtures, goal subjects,
what the layout extraction and the env set-up need) and :func:`bddl_symbols` (the symbol table the
scripted expert plans from: objects, fixtures, regions and the goal's atoms).

Writing: the project's own benchmark task files, a standard LIBERO task plus obstacles and a
pedestal. For every task, the standard LIBERO BDDL (shipped with hf-libero) is rewritten with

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from knows_drake.benchmark.obstacles import (
    ObstacleModel,
    PedestalModel,
    benchmark_cache_dir,
    write_text_atomically,
)
from knows_drake.sim.libero_setup import task_bddl_file

__all__ = [
    "OBSTACLE_CATEGORY_SUFFIX",
    "PARKING_REGION_PREFIX",
    "PEDESTAL_CATEGORIES",
    "WORKSPACE_CATEGORIES",
    "BddlObject",
    "BddlProblem",
    "BddlSymbols",
    "BenchmarkTaskFile",
    "GoalPredicate",
    "benchmark_bddl_text",
    "bddl_symbols",
    "parking_position",
    "parse_bddl",
    "section_bounds",
    "tokenise_sexpr",
    "workspace_fixture",
    "write_benchmark_bddl",
]

PEDESTAL_CATEGORIES = frozenset({"box_base", "box_small_base"})
OBSTACLE_CATEGORY_SUFFIX = "_obstacle"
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


# --------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class BddlObject:
    name: str  # instance, e.g. "moka_pot_obstacle_1"
    category: str  # class in LIBERO's object registry, e.g. "moka_pot_obstacle"

    @property
    def is_obstacle(self) -> bool:
        return self.category.endswith(OBSTACLE_CATEGORY_SUFFIX)

    @property
    def is_pedestal(self) -> bool:
        return self.category in PEDESTAL_CATEGORIES


@dataclass(frozen=True)
class BddlProblem:
    """What the layout extraction and the env set-up need from a BDDL file."""

    problem_name: str  # e.g. "LIBERO_Tabletop_Manipulation"
    language: str  # the (:language ...) words, case kept
    objects: tuple[BddlObject, ...]  # free objects in (:objects ...) order
    fixtures: tuple[BddlObject, ...]
    obj_of_interest: tuple[str, ...]
    goal_subjects: tuple[str, ...]  # first argument of each goal predicate: what gets moved

    def object_named(self, name: str) -> BddlObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(f"{name!r} is not an object of this problem; objects: {self.object_names}")

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(obj.name for obj in self.objects)

    @property
    def obstacles(self) -> tuple[BddlObject, ...]:
        return tuple(obj for obj in self.objects if obj.is_obstacle)

    @property
    def pedestals(self) -> tuple[BddlObject, ...]:
        return tuple(obj for obj in self.objects if obj.is_pedestal)

    @property
    def target_objects(self) -> tuple[str, ...]:
        """Free objects the goal moves, in goal order (fixture regions excluded)."""
        names = set(self.object_names)
        return tuple(dict.fromkeys(s for s in self.goal_subjects if s in names))


def tokenise_sexpr(text: str) -> list[Any]:
    """Nested lists of words, as LIBERO's BDDL scanner builds them (';' comments dropped)."""
    text = re.sub(r";[^\n]*", "", text)
    stack: list[list[Any]] = [[]]
    for token in re.findall(r"[()]|[^\s()]+", text):
        if token == "(":
            stack.append([])
        elif token == ")":
            if len(stack) == 1:
                raise ValueError("unbalanced ')' in BDDL")
            group = stack.pop()
            stack[-1].append(group)
        else:
            stack[-1].append(token)
    if len(stack) != 1 or len(stack[0]) != 1:
        raise ValueError("unbalanced '(' or several top-level expressions in BDDL")
    return stack[0][0]


def _typed_list(words: Sequence[str], section: str) -> tuple[BddlObject, ...]:
    """``a b - cat c - cat2`` -> objects, in order. LIBERO keys by category, so no repeats."""
    result: list[BddlObject] = []
    pending: list[str] = []
    seen_categories: set[str] = set()
    items = list(words)
    while items:
        word = items.pop(0)
        if word != "-":
            pending.append(word)
            continue
        if not items or not pending:
            raise ValueError(f"malformed typed list in BDDL section {section}")
        category = items.pop(0)
        if category in seen_categories:
            # LIBERO's parser would keep only the last list of a repeated category.
            raise ValueError(f"category {category!r} appears twice in BDDL section {section}")
        seen_categories.add(category)
        result.extend(BddlObject(name, category) for name in pending)
        pending = []
    if pending:
        raise ValueError(f"BDDL section {section} ends with untyped names {pending}")
    return tuple(result)


def _goal_subjects(expression: Any) -> list[str]:
    if not isinstance(expression, list) or not expression:
        return []
    head = expression[0]
    if isinstance(head, str) and head.lower() in ("and", "or", "not"):
        return [s for sub in expression[1:] for s in _goal_subjects(sub)]
    if isinstance(head, str) and len(expression) >= 2 and isinstance(expression[1], str):
        return [expression[1]]
    return []


def _problem_sections(text: str, where: str) -> dict[str, list[Any]]:
    """The sections of a ``(define ...)`` problem, keyed by their head, heads dropped."""
    try:
        tree = tokenise_sexpr(text)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error
    if not (isinstance(tree, list) and tree and tree[0] == "define"):
        raise ValueError(f"{where} is not a BDDL problem: it does not start with (define ...)")
    return {
        group[0]: group[1:]
        for group in tree[1:]
        if isinstance(group, list) and group and isinstance(group[0], str)
    }


def _words(sections: dict[str, list[Any]], key: str) -> list[str]:
    return [w for w in sections.get(key, []) if isinstance(w, str)]


def parse_bddl(path: str | Path) -> BddlProblem:
    """Parse the parts of a LIBERO BDDL problem file that SafeLIBERO tooling needs."""
    path = Path(path)
    sections = _problem_sections(path.read_text(), str(path))
    missing = [key for key in ("problem", ":objects", ":goal") if key not in sections]
    if missing:
        raise ValueError(f"{path} lacks the BDDL sections {missing}")
    return BddlProblem(
        problem_name=sections["problem"][0],
        language=" ".join(_words(sections, ":language")),
        objects=_typed_list(_words(sections, ":objects"), ":objects"),
        fixtures=_typed_list(_words(sections, ":fixtures"), ":fixtures"),
        obj_of_interest=tuple(_words(sections, ":obj_of_interest")),
        goal_subjects=tuple(
            s for expression in sections[":goal"] for s in _goal_subjects(expression)
        ),
    )


@dataclass(frozen=True)
class GoalPredicate:
    """One atom of a BDDL goal, e.g. GoalPredicate("On", ("akita_black_bowl_1", "plate_1"))."""

    name: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class BddlSymbols:
    """What a BDDL problem declares: objects and fixtures with their types, regions' targets."""

    objects: Mapping[str, str]  # movable object name -> type (e.g. "akita_black_bowl")
    fixtures: Mapping[str, str]  # fixture name -> type (e.g. "flat_stove")
    regions: Mapping[str, str]  # full region name (target + "_" + region) -> target name
    goal: tuple[GoalPredicate, ...]


def _goal_atoms(expression: Any) -> list[GoalPredicate]:
    if not isinstance(expression, list) or not expression:
        raise ValueError(f"malformed goal expression {expression!r}")
    head = expression[0]
    if isinstance(head, str) and head.lower() == "and":
        return [atom for sub in expression[1:] for atom in _goal_atoms(sub)]
    if not all(isinstance(x, str) for x in expression):
        raise ValueError(f"unsupported goal expression {expression!r} (only And of atoms)")
    return [GoalPredicate(head, tuple(expression[1:]))]


def bddl_symbols(text: str) -> BddlSymbols:
    """Objects, fixtures, regions and goal atoms of a BDDL problem's text (no simulation).

    Unlike :func:`parse_bddl` it keeps the goal's atoms whole and names regions, and it refuses
    goals other than an And of atoms (the only ones the scripted expert plans for).
    """
    sections = _problem_sections(text, "the BDDL text")
    regions: dict[str, str] = {}
    for region in sections.get(":regions", []):
        if not isinstance(region, list) or not region:
            continue
        target = next(
            (x[1] for x in region[1:] if isinstance(x, list) and x and x[0] == ":target"), None
        )
        if target is not None:
            regions[f"{target}_{region[0]}"] = target
    goal_section = sections.get(":goal")
    if not goal_section:
        raise ValueError("BDDL problem has no (:goal ...)")
    return BddlSymbols(
        objects=_typed_names(_words(sections, ":objects"), ":objects"),
        fixtures=_typed_names(_words(sections, ":fixtures"), ":fixtures"),
        regions=regions,
        goal=tuple(atom for expression in goal_section for atom in _goal_atoms(expression)),
    )


def _typed_names(words: Sequence[str], section: str) -> dict[str, str]:
    """``a b - cat c - cat2`` -> {a: cat, b: cat, c: cat2}."""
    return {obj.name: obj.category for obj in _typed_list(words, section)}


# --------------------------------------------------------------------------------------------
# Writing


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
