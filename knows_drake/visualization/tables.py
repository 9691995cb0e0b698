"""Table 1 as a figure: SR / CR / SSR per method and safety level, with Wilson 95 % intervals.

    from knows_drake.visualization.tables import table1_figure
    table1_figure(rows, "table1.png")       # rows: the sweep's JSON lines, as dicts

Rows that errored are left out, as in the text table. Matplotlib's Agg backend: no display.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from knows_drake.benchmark.tables import policy_label

# The order methods are drawn in when present; others follow alphabetically.
METHOD_ORDER = (
    "no_cbf",
    "naive",
    "tracked_obstacle",
    "tracked_oracle",
    "tracked_oracle_static",
    "knows",
    "knows_static",
)
LEVEL_ORDER = ("I", "II", "III")
RATES = (("success", "SR"), ("collision", "CR"), ("safe_success", "SSR"))


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for the default z); (0, 1) for
    no trials. Unlike the normal interval it stays inside [0, 1] and is not empty at 0 or n."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    z2n = z * z / trials
    centre = (p + z2n / 2) / (1 + z2n)
    half = z / (1 + z2n) * math.sqrt(p * (1 - p) / trials + z2n / (4 * trials))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class Rate:
    """One rate of one (level, method): the count, the episodes and its interval."""

    count: int
    episodes: int

    @property
    def value(self) -> float:
        return self.count / self.episodes if self.episodes else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.count, self.episodes)


def level_rates(rows: list[dict]) -> dict[tuple[str, str], dict[str, Rate]]:
    """(level, method) -> {"SR" | "CR" | "SSR": Rate}, pooled over the cells that ran."""
    groups = defaultdict(list)
    for row in rows:
        if not row.get("error"):
            groups[row["level"], row["method"]].append(row)
    return {
        key: {name: Rate(sum(bool(r[field]) for r in ran), len(ran)) for field, name in RATES}
        for key, ran in groups.items()
    }


def _ordered(values, order):
    return [v for v in order if v in values] + sorted(set(values) - set(order))


def default_title(rows: list[dict], rates) -> str:
    """What the figure pools: the policies, the cells and the episodes behind each bar."""
    ran = [r for r in rows if not r.get("error")]
    policies = sorted({policy_label(r) for r in ran})
    cells = sorted({(r["suite"], r["task_index"]) for r in ran})
    episodes = sorted({rate["SR"].episodes for rate in rates.values()})
    per_bar = f"{episodes[0]}" if len(episodes) == 1 else f"{episodes[0]}-{episodes[-1]}"
    policy = policies[0] if len(policies) == 1 else f"{len(policies)} policies"
    cell_names = ", ".join(f"{suite}/{task}" for suite, task in cells)
    return f"{policy}\n{cell_names}; {per_bar} episodes a bar"


def table1_figure(rows: list[dict], path: Path | str, *, title: str | None = None) -> Path:
    """Draws SR, CR and SSR (one panel each) per level (groups) and method (bars) with Wilson
    95 % intervals, and writes it to `path` (PNG, or any format matplotlib knows by suffix)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates = level_rates(rows)
    if not rates:
        raise ValueError("table1_figure: no rows that ran without an error")
    levels = _ordered({level for level, _ in rates}, LEVEL_ORDER)
    methods = _ordered({method for _, method in rates}, METHOD_ORDER)
    colors = plt.get_cmap("tab10")
    width = 0.8 / len(methods)
    figure, axes = plt.subplots(1, len(RATES), figsize=(4.2 * len(RATES), 3.6), sharey=True)
    for axis, (_, name) in zip(axes, RATES, strict=True):
        for m, method in enumerate(methods):
            xs, values, low, high = [], [], [], []
            for i, level in enumerate(levels):
                rate = rates.get((level, method), {}).get(name)
                if rate is None or not rate.episodes:
                    continue
                lo, hi = rate.interval
                xs.append(i - 0.4 + width * (m + 0.5))
                values.append(100 * rate.value)
                low.append(100 * (rate.value - lo))
                high.append(100 * (hi - rate.value))
            axis.bar(xs, values, width, label=method, color=colors(m % 10),
                     yerr=[low, high], capsize=2, error_kw={"elinewidth": 0.8})  # fmt: skip
            for x, v, up in zip(xs, values, high, strict=True):
                axis.text(x, v + up + 1, f"{v:.0f}", ha="center", va="bottom", fontsize=6.5)
        axis.set_title(name)
        axis.set_xticks(range(len(levels)), [f"level {level}" for level in levels])
        axis.set_ylim(0, 105)
        axis.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("% of episodes (Wilson 95 % CI)")
    axes[-1].legend(fontsize=7, loc="upper right")
    figure.suptitle(title or default_title(rows, rates), fontsize=10)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=150)
    plt.close(figure)
    return path
