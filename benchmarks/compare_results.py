"""Two versions of a SafeLIBERO sweep on the same episodes: SR / CR / SSR per level and method,
matched episode by episode, with Fisher's exact p between the two and the rotation the filter
added (`filter_added_rotation_*`).

Only episodes present (and not errored) in both files count, so a sweep cut short compares
what it ran. Rows are matched by (cell, episode, method, policy and setting), the setting
including the robot body and the filter's normal start, so rows of different bodies never
pair up, unless `--across` names the one setting the two files are meant to differ in:

    python benchmarks/compare_results.py BEFORE.jsonl AFTER.jsonl [--labels before,after]
    python benchmarks/compare_results.py ONE_ELLIPSOID.jsonl ARM.jsonl --across robot_body
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.stats import fisher_exact

from knows_drake.benchmark.jobs import read_results
from knows_drake.benchmark.tables import policy_label

# The settings a comparison may be made across (row fields; a row without one has its default).
SETTINGS = ("robot_body", "recovery_step", "plant", "initial_normal", "hidden_side", "segmenter")


def _key(row: dict, across: str | None = None) -> tuple:
    if across is not None:
        row = {field: value for field, value in row.items() if field != across}
    return row["key"], row["method"], policy_label(row)


def matched(
    before: list[dict], after: list[dict], across: str | None = None
) -> list[tuple[dict, dict]]:
    """Pairs (before, after) of the same episode, method and setting, both without an error;
    `across`: one setting (of SETTINGS) in which the pair may differ."""
    if across is not None and across not in SETTINGS:
        raise ValueError(f"across must be one of {', '.join(SETTINGS)}, not {across!r}")
    first = {_key(r, across): r for r in before if not r["error"]}
    return [
        (first[_key(r, across)], r) for r in after if not r["error"] and _key(r, across) in first
    ]


def _count(rows: list[dict], field: str) -> int:
    return sum(bool(r[field]) for r in rows)


def _fisher(a: int, b: int, n: int) -> float:
    return float(fisher_exact([[a, n - a], [b, n - b]])[1])


def _mrad(rows: list[dict], field: str, reduce) -> str:
    values = [r[field] for r in rows if r.get(field) is not None]
    return f"{1e3 * reduce(values):.1f}" if values else "-"


def comparison_table(pairs: list[tuple[dict, dict]], labels=("before", "after")) -> str:
    """One row per level and method (pooled over cells): counts and Fisher p."""
    b, a = labels
    lines = [
        f"| level | method | n | SR {b} / {a} (p) | CR {b} / {a} (p) | SSR {b} / {a} | "
        f"added rot. mean {b} / {a} [mrad] | max {b} / {a} [mrad] | e-stops {b} / {a} |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    groups = defaultdict(list)
    for pair in pairs:
        groups[(pair[1]["level"], pair[1]["method"])].append(pair)
    for (level, method), group in sorted(groups.items()):
        first, second = [p[0] for p in group], [p[1] for p in group]
        n = len(group)

        def counted(field, first=first, second=second, n=n):
            x, y = _count(first, field), _count(second, field)
            return f"{x} / {y} ({_fisher(x, y, n):.2f})"

        stops = f"{sum(r['emergency_stops'] > 0 for r in first)} / "
        stops += f"{sum(r['emergency_stops'] > 0 for r in second)}"
        lines.append(
            f"| {level} | {method} | {n} | {counted('success')} | {counted('collision')} | "
            f"{_count(first, 'safe_success')} / {_count(second, 'safe_success')} | "
            f"{_mrad(first, 'filter_added_rotation_mean', np.mean)} / "
            f"{_mrad(second, 'filter_added_rotation_mean', np.mean)} | "
            f"{_mrad(first, 'filter_added_rotation_max', max)} / "
            f"{_mrad(second, 'filter_added_rotation_max', max)} | {stops} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--labels", default="before,after", help="the two columns' names")
    parser.add_argument(
        "--across", choices=SETTINGS, help="pair episodes whose rows differ in this setting"
    )
    args = parser.parse_args(argv)
    labels = tuple(args.labels.split(","))
    if len(labels) != 2:
        raise SystemExit("--labels takes two names, e.g. before,after")
    before, after = read_results(args.before), read_results(args.after)
    pairs = matched(before, after, args.across)
    print(
        f"{len(pairs)} matched episodes ({len(before)} rows in {args.before.name}, "
        f"{len(after)} in {args.after.name})"
    )
    print(comparison_table(pairs, labels))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
