"""The offline re-scoring of logged attention frames (benchmarks/target_accuracy.py): each
frame's estimator decision under a window K, area exponent beta and margin delta, classified by
what it does to the filter, and the rates and tables over a grid of those settings. The decision
depends on (K, beta, delta) only through the per-frame attention masses and unoccluded areas, so
one set of recorded episodes scores every setting.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from knows_drake.attention.head_selection import phase_objects
from knows_drake.attention.target import (
    FrameRecord,
    TargetEstimatorConfig,
    densities,
    select_target,
    window_totals,
)

OUTCOMES = ("correct", "task_object", "obstacle", "abstain")
WINDOWS = (1, 3, 5, 10)
BETAS = (-1.0, -0.5, 0.0)
DELTAS = (0.0, 0.1, 0.2, 0.3, 0.5)


def outcome(decision: str | None, focus: str, other: str | None) -> str:
    """correct: the focus (the target while reaching, the destination while placing);
    task_object: the other task object, still not an obstacle, so harmless to the filter;
    obstacle: neither, an object the filter then ignores (the dangerous error); abstain: no
    target, every object an obstacle (safe, but the real target blocks the grasp)."""
    if decision is None:
        return "abstain"
    if decision == focus:
        return "correct"
    return "task_object" if decision == other else "obstacle"


@dataclass(frozen=True)
class Setting:
    window: int
    beta: float
    delta: float

    def config(self) -> TargetEstimatorConfig:
        return TargetEstimatorConfig(window=self.window, beta=self.beta, delta=self.delta)


def replay(episode: dict, config: TargetEstimatorConfig) -> list[tuple[str, str]]:
    """(phase, outcome) of each frame of `episode` under `config` (the estimator's own window,
    density and selection functions, on the logged per-frame masses and areas)."""
    window, decisions = [], []
    target, destination = episode["target_object"], episode["destination"]
    for frame in episode["frames"]:
        window = [*window, FrameRecord(frame["mass"], frame["area"])][-config.window :]
        mass, area = window_totals(window)
        density = densities(mass, area, config.beta, config.min_area, len(window))
        decision = None
        if len(window) >= config.frames_needed:
            decision, _, _ = select_target(density, config)
        focus, other = phase_objects(frame["phase"], target, destination)
        decisions.append((frame["phase"], outcome(decision, focus, other)))
    return decisions


def rates(episodes: list[dict], config: TargetEstimatorConfig) -> dict:
    """Per phase ('reach', 'place', 'all'): frames and the fraction of each outcome."""
    counts = {phase: dict.fromkeys(OUTCOMES, 0) for phase in ("reach", "place", "all")}
    for episode in episodes:
        for phase, result in replay(episode, config):
            counts[phase][result] += 1
            counts["all"][result] += 1
    table = {}
    for phase, count in counts.items():
        total = sum(count.values())
        table[phase] = {"frames": total} | {
            k: (v / total if total else float("nan")) for k, v in count.items()
        }
    return table


def _cell(rates_: dict, phase: str) -> str:
    r = rates_[phase]
    return f"{100 * r['correct']:.0f} / {100 * r['obstacle']:.0f} / {100 * r['abstain']:.0f}"


def table(episodes: list[dict], settings) -> str:
    lines = [
        "| K | beta | delta | reach: correct / obstacle / abstain (%) | place: correct / "
        "obstacle / abstain (%) | all: correct | all: obstacle | frames |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for setting in settings:
        r = rates(episodes, setting.config())
        lines.append(
            f"| {setting.window} | {setting.beta:g} | {setting.delta:g} | {_cell(r, 'reach')} | "
            f"{_cell(r, 'place')} | {100 * r['all']['correct']:.0f} | "
            f"{100 * r['all']['obstacle']:.0f} | {r['all']['frames']} |"
        )
    return "\n".join(lines)


def best_settings(episodes: list[dict], count: int = 5) -> list[Setting]:
    """The grid's settings ranked by correct minus twice the obstacle rate (naming an obstacle
    as the target removes it from the filter)."""
    grid = [Setting(*values) for values in itertools.product(WINDOWS, BETAS, DELTAS)]

    def score(setting):
        r = rates(episodes, setting.config())["all"]
        return r["correct"] - 2 * r["obstacle"]

    return sorted(grid, key=score, reverse=True)[:count]
