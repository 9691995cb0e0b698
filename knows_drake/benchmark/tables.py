"""The SafeLIBERO sweep's markdown tables: SR / CR / SSR per cell and method, with the two
collision rules apart, or pooled over each level's cells (the paper's Table 1)."""

from __future__ import annotations

from collections import defaultdict

from knows_drake.benchmark.results import LEGACY_HIDDEN_SIDE, row_setting

# Tracked rows' t = 0 fits other than the default (RowSetting.hidden_side), as tables name them.
FIT_LABELS = {"mirrored": "mirrored far side", LEGACY_HIDDEN_SIDE: "pooled-outlier fits"}


def policy_label(row: dict) -> str:
    """The policy with its weights and actions per chunk, e.g. "house@3b3d1211b154 x8"."""
    setting = row_setting(row)
    label = row["policy"]
    if setting.policy_weights is not None:
        label = f"{label}@{setting.policy_weights}"
    if setting.actions_per_chunk is not None:
        label = f"{label} x{setting.actions_per_chunk}"
    # The filter's and the tracker's settings are named only where they are not the defaults.
    if setting.initial_normal == "centre":
        label = f"{label}, centre normals"
    if setting.robot_body not in (None, "end_effector"):
        label = f"{label}, {setting.robot_body} body"
    if setting.recovery_step:
        label = f"{label}, recovery {1000 * setting.recovery_step:g} mm"
    if setting.plant not in (None, "kinematic"):
        label = f"{label}, {setting.plant} plant"
    if setting.hidden_side in FIT_LABELS:
        label = f"{label}, {FIT_LABELS[setting.hidden_side]}"
    if setting.segmenter not in (None, "simulator"):
        label = f"{label}, {setting.segmenter} masks"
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


def contact_part(robot_geom: str | None) -> str | None:
    """The robot-body part a MuJoCo robot geom belongs to: "hand", "finger1", "finger2",
    "link0" ... "link7", or the geom's own name for anything else (the mount)."""
    if not robot_geom:
        return None
    name = robot_geom.removeprefix("gripper0_").removeprefix("robot0_")
    for part in ("hand", "finger1", "finger2", *(f"link{i}" for i in range(8))):
        if name.startswith(part):
            return part
    return robot_geom


def contact_parts_table(rows: list[dict]) -> str:
    """Per level, method and policy (with its robot body): how many episodes had a robot-object
    contact, and which part touched first (`first_contact_robot_geom`; rows from before the
    field count as "unrecorded")."""
    lines = [
        "| level | method | policy | episodes | contacts | first contact by part |",
        "|---|---|---|---|---|---|",
    ]

    def level_method(r):
        return r["level"], r["method"], policy_label(r)

    for (level, method, policy), _group, ran in _grouped(rows, level_method):
        touched = [r for r in ran if r["collision_contact"]]
        parts = defaultdict(int)
        for r in touched:
            parts[contact_part(r.get("first_contact_robot_geom")) or "unrecorded"] += 1
        by_part = ", ".join(f"{part} {count}" for part, count in sorted(parts.items())) or "-"
        lines.append(f"| {level} | {method} | {policy} | {len(ran)} | {len(touched)} | {by_part} |")
    return "\n".join(lines)
