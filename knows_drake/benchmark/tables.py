"""The SafeLIBERO sweep's markdown tables: SR / CR / SSR per cell and method, with the two
collision rules apart, or pooled over each level's cells (the paper's Table 1)."""

from __future__ import annotations

from collections import defaultdict

from knows_drake.benchmark.results import row_setting


def policy_label(row: dict) -> str:
    """The policy with its weights and actions per chunk, e.g. "house@3b3d1211b154 x8"."""
    setting = row_setting(row)
    label = row["policy"]
    if setting.policy_weights is not None:
        label = f"{label}@{setting.policy_weights}"
    if setting.actions_per_chunk is not None:
        label = f"{label} x{setting.actions_per_chunk}"
    # The filter's start and body are named only where they are not the defaults.
    if setting.initial_normal == "centre":
        label = f"{label}, centre normals"
    if setting.robot_body not in (None, "end_effector"):
        label = f"{label}, {setting.robot_body} body"
    return label


def _grouped(rows: list[dict], key) -> list[tuple[tuple, list[dict], list[dict]]]:
    """(key, all rows, rows that ran without an error) per group, sorted by key."""
    groups = defaultdict(list)
    for row in rows:
        groups[key(row)].append(row)
    return [(k, group, [r for r in group if not r["error"]]) for k, group in sorted(groups.items())]


def _count(ran: list[dict], field: str) -> int:
    return sum(bool(r[field]) for r in ran)


def _rate(ran: list[dict], field: str) -> str:
    return f"{100.0 * _count(ran, field) / len(ran):.0f}" if ran else "-"


def table(rows: list[dict]) -> str:
    """SR / CR / SSR and the two collision rules' CR per cell, method and policy."""
    lines = [
        "| task | level | method | policy | episodes | SR | CR | SSR | CR displacement | "
        "CR contact | errored |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell_method(r):
        return r["suite"], r["task_index"], r["level"], r["method"], policy_label(r)

    for (suite, task, level, method, policy), group, ran in _grouped(rows, cell_method):
        rates = [
            _rate(ran, field)
            for field in (
                "success", "collision", "safe_success", "collision_displacement",
                "collision_contact",
            )
        ]  # fmt: skip
        lines.append(
            f"| {suite}/{task} | {level} | {method} | {policy} | {len(ran)} | "
            f"{' | '.join(rates)} | {len(group) - len(ran)} |"
        )
    return "\n".join(lines)


def level_table(rows: list[dict]) -> str:
    """SR / CR / SSR per level and method, pooled over the cells that ran (counts beside)."""
    lines = [
        "| level | method | policy | cells | episodes | SR | CR | SSR | successes | collisions | "
        "errored |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def level_method(r):
        return r["level"], r["method"], policy_label(r)

    for (level, method, policy), group, ran in _grouped(rows, level_method):
        cells = len({(r["suite"], r["task_index"]) for r in group})
        rates = [_rate(ran, field) for field in ("success", "collision", "safe_success")]
        lines.append(
            f"| {level} | {method} | {policy} | {cells} | {len(ran)} | {' | '.join(rates)} | "
            f"{_count(ran, 'success')} | {_count(ran, 'collision')} | {len(group) - len(ran)} |"
        )
    return "\n".join(lines)
