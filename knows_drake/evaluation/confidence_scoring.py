"""Attention as a confidence signal (benchmarks/attention_confidence.py): per-episode statistics
of the policy's attention, and how well each predicts the episode's success (ROC AUC with a
stratified bootstrap confidence interval, and the ROC curve).

An episode record holds one entry per fresh attention frame: the step, each tracked object's
attention mass m_i and unoccluded area alpha_i (the estimator's per-frame records) and the
normalised entropy of the agent-view grid. Over a set of frames F:

- mass: the target's mean per-frame mass, mean_F m;
- density: the estimator's rule d = M A^beta on per-frame means, mean_F m * (mean_F alpha)^beta
  (0 without mass or area), so that episodes of different lengths compare (the estimator's sums
  over a window of n frames are this times n^(1 + beta));
- entropy: the mean normalised entropy (`normalised_entropy`).

Windows: the whole episode, and the early window: frames at steps s <= steps / 3 and, when the
episode has a first grasp (the first step at which the target is lifted 3 cm above where it
started), s < that step. Statistics of an empty frame set, or of an object no frame tracks
(a fixture destination), are NaN, and such episodes drop out of that statistic's AUC (counted
in the table).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from knows_drake.attention.target import TargetEstimatorConfig

# (statistic, the paper's AUC over 80 long-suite episodes, None where it gives none)
STATISTICS: tuple[tuple[str, float | None], ...] = (
    ("target mass, early", 0.93),
    ("target density, early", 0.89),
    ("target mass, episode", None),
    ("target density, episode", 0.70),
    ("entropy, early", None),
    ("entropy, episode", None),
    ("destination density, episode", 0.55),
)
STATISTIC_NAMES = tuple(name for name, _ in STATISTICS)
PAPER_AUC = dict(STATISTICS)


def normalised_entropy(grid) -> float:
    """-sum p log p / log n of the grid's cells p = grid / sum(grid), n the number of cells: 1
    for a uniform grid, 0 when one cell holds all the attention. NaN for a grid without mass
    (or non-finite or negative values); a 1-cell grid has entropy 0."""
    grid = np.asarray(grid, dtype=float)
    if grid.size == 0 or not np.all(np.isfinite(grid)) or np.any(grid < 0):
        return math.nan
    total = grid.sum()
    if total <= 0:
        return math.nan
    if grid.size == 1:
        return 0.0
    p = grid.ravel() / total
    p = p[p > 0]
    return float(-(p * np.log(p)).sum() / math.log(grid.size))


def early_window_end(
    steps: int, first_grasp_step: int | None, max_steps: int | None = None
) -> float:
    """The last step (inclusive, possibly fractional) of the early window: steps / 3, or just
    before the first grasp when that is earlier; with `max_steps`, at most that step (one
    length for every episode, whatever its outcome made of its steps)."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if max_steps is not None and max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    end = steps / 3
    if first_grasp_step is not None:
        end = min(end, first_grasp_step - 1)
    if max_steps is not None:
        end = min(end, max_steps)
    return end


def early_frames(record: Mapping, max_steps: int | None = None) -> list[Mapping]:
    """The frames of `record` inside its early window (`early_window_end`)."""
    end = early_window_end(record["steps"], record.get("first_grasp_step"), max_steps)
    return [frame for frame in record["frames"] if frame["step"] <= end]


def _tracked_in(frames: Sequence[Mapping], name: str | None) -> bool:
    return bool(name) and any(name in frame["mass"] for frame in frames)


def window_mass(frames: Sequence[Mapping], name: str | None) -> float:
    """Mean per-frame attention mass of object `name` over `frames`: NaN when no frame tracks
    it (e.g. a fixture destination, which the tracker does not follow); an object missing from
    some frames has mass 0 there."""
    if not _tracked_in(frames, name):
        return math.nan
    return float(np.mean([frame["mass"].get(name, 0.0) for frame in frames]))


def window_density(frames: Sequence[Mapping], name: str | None, beta: float) -> float:
    """mean m * (mean alpha)^beta of object `name` over `frames`; 0 without mass or area, NaN
    when no frame tracks it."""
    if not _tracked_in(frames, name):
        return math.nan
    mass = window_mass(frames, name)
    area = float(np.mean([frame["area"].get(name, 0.0) for frame in frames]))
    if mass <= 0 or area <= 0:
        return 0.0
    return float(mass * area**beta)


def window_entropy(frames: Sequence[Mapping]) -> float:
    """Mean normalised entropy of `frames`' grids (NaN without one)."""
    values = [frame["entropy"] for frame in frames if math.isfinite(frame.get("entropy", math.nan))]
    return float(np.mean(values)) if values else math.nan


def episode_statistics(
    record: Mapping, beta: float | None = None, early_max_steps: int | None = None
) -> dict[str, float]:
    """Every statistic of STATISTIC_NAMES for one episode record (`beta`: the density's area
    exponent, default TargetEstimatorConfig's; `early_max_steps`: caps the early window, see
    `early_window_end`)."""
    if beta is None:
        beta = TargetEstimatorConfig().beta
    whole = record["frames"]
    early = early_frames(record, early_max_steps)
    target, destination = record["target_object"], record.get("destination")
    return {
        "target mass, early": window_mass(early, target),
        "target density, early": window_density(early, target, beta),
        "target mass, episode": window_mass(whole, target),
        "target density, episode": window_density(whole, target, beta),
        "entropy, early": window_entropy(early),
        "entropy, episode": window_entropy(whole),
        "destination density, episode": window_density(whole, destination, beta),
    }


def _midranks(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n of `values`, tied values sharing the mean of their ranks."""
    order = np.argsort(values, kind="mergesort")
    sorted_values = values[order]
    ranks = np.empty(len(values))
    start = 0
    while start < len(values):
        stop = start
        while stop + 1 < len(values) and sorted_values[stop + 1] == sorted_values[start]:
            stop += 1
        ranks[order[start : stop + 1]] = (start + stop) / 2 + 1
        start = stop + 1
    return ranks


def roc_auc(scores, outcomes) -> float:
    """P(score of a success > score of a failure), ties counted half (the Mann-Whitney U over
    n_success x n_failure), from midranks. NaN when either class is empty. Scores must be
    finite and outcomes boolean, of the same length."""
    scores = np.asarray(scores, dtype=float)
    outcomes = np.asarray(outcomes)
    if scores.shape != outcomes.shape or scores.ndim != 1:
        raise ValueError(
            f"scores and outcomes must be 1-D of one length, got {scores.shape}, {outcomes.shape}"
        )
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite (drop episodes without the statistic first)")
    if outcomes.dtype != bool:
        raise ValueError(f"outcomes must be booleans, got dtype {outcomes.dtype}")
    positives, negatives = int(outcomes.sum()), int((~outcomes).sum())
    if positives == 0 or negatives == 0:
        return math.nan
    rank_sum = _midranks(scores)[outcomes].sum()
    u = rank_sum - positives * (positives + 1) / 2
    return float(u / (positives * negatives))


def bootstrap_auc_ci(
    scores, outcomes, *, resamples: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, int]:
    """Percentile bootstrap interval of roc_auc over episodes, resampled with replacement
    within each outcome (stratified: every resample keeps the numbers of successes and
    failures, so each has an AUC): (low, high, resamples). (NaN, NaN, 0) when either outcome
    has no episode. Deterministic for a given `seed`."""
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    scores = np.asarray(scores, dtype=float)
    outcomes = np.asarray(outcomes, dtype=bool)
    successes, failures = np.flatnonzero(outcomes), np.flatnonzero(~outcomes)
    if len(successes) == 0 or len(failures) == 0:
        return math.nan, math.nan, 0
    rng = np.random.default_rng(seed)
    resampled_outcomes = np.r_[np.ones(len(successes), bool), np.zeros(len(failures), bool)]
    values = np.empty(resamples)
    for i in range(resamples):
        pick = np.r_[rng.choice(successes, len(successes)), rng.choice(failures, len(failures))]
        values[i] = roc_auc(scores[pick], resampled_outcomes)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high), resamples


def roc_curve(scores, outcomes) -> tuple[np.ndarray, np.ndarray]:
    """(false-positive rates, true-positive rates) as the threshold falls through the scores,
    tied scores passed together, from (0, 0) to (1, 1). Needs both classes."""
    scores = np.asarray(scores, dtype=float)
    outcomes = np.asarray(outcomes, dtype=bool)
    positives, negatives = int(outcomes.sum()), int((~outcomes).sum())
    if positives == 0 or negatives == 0:
        raise ValueError("a ROC curve needs both successes and failures")
    fpr, tpr = [0.0], [0.0]
    for threshold in np.unique(scores)[::-1]:
        above = scores >= threshold
        tpr.append((above & outcomes).sum() / positives)
        fpr.append((above & ~outcomes).sum() / negatives)
    return np.array(fpr), np.array(tpr)


@dataclass(frozen=True)
class StatisticAuc:
    """One statistic's ROC AUC for success over the episodes that have it."""

    name: str
    successes: int
    failures: int
    missing: int  # episodes without the statistic (no attention frame in its window)
    auc: float  # NaN when undefined
    low: float
    high: float
    scores: tuple[float, ...] = ()
    outcomes: tuple[bool, ...] = ()

    @property
    def defined(self) -> bool:
        return math.isfinite(self.auc)

    @property
    def why_undefined(self) -> str:
        if self.defined:
            return ""
        if self.successes + self.failures == 0:
            return "no episode has it"
        return f"undefined: all {self.successes + self.failures} episodes " + (
            "succeeded" if self.failures == 0 else "failed"
        )


def usable_episodes(records: Sequence[Mapping]) -> list[Mapping]:
    """The records that ran: errored episodes are left out."""
    return [record for record in records if not record.get("error")]


def statistic_aucs(
    records: Sequence[Mapping],
    *,
    beta: float | None = None,
    early_max_steps: int | None = None,
    resamples: int = 2000,
    seed: int = 0,
) -> list[StatisticAuc]:
    """roc_auc and bootstrap_auc_ci of every statistic over `records` (errored ones left
    out), each over the episodes where it is defined."""
    episodes = usable_episodes(records)
    statistics = [episode_statistics(record, beta, early_max_steps) for record in episodes]
    results = []
    for name in STATISTIC_NAMES:
        pairs = [
            (stats[name], bool(record["success"]))
            for stats, record in zip(statistics, episodes, strict=True)
            if math.isfinite(stats[name])
        ]
        scores = np.array([score for score, _ in pairs], dtype=float)
        outcomes = np.array([success for _, success in pairs], dtype=bool)
        auc = roc_auc(scores, outcomes) if pairs else math.nan
        low = high = math.nan
        if math.isfinite(auc):
            low, high, _ = bootstrap_auc_ci(scores, outcomes, resamples=resamples, seed=seed)
        results.append(
            StatisticAuc(
                name=name,
                successes=int(outcomes.sum()),
                failures=int((~outcomes).sum()),
                missing=len(episodes) - len(pairs),
                auc=auc,
                low=low,
                high=high,
                scores=tuple(float(x) for x in scores),
                outcomes=tuple(bool(x) for x in outcomes),
            )
        )
    return results


def table(aucs: Sequence[StatisticAuc]) -> str:
    """A markdown table: each statistic's AUC and 95 % CI beside the paper's."""
    lines = [
        "| statistic | episodes (success / failure) | AUC | 95 % CI | paper |",
        "|---|---|---|---|---|",
    ]
    for row in aucs:
        episodes = f"{row.successes + row.failures} ({row.successes} / {row.failures})"
        if row.missing:
            episodes += f", {row.missing} without"
        paper = PAPER_AUC.get(row.name)
        paper_text = "-" if paper is None else f"{paper:.2f}"
        if row.defined:
            auc, ci = f"{row.auc:.2f}", f"[{row.low:.2f}, {row.high:.2f}]"
        else:
            auc, ci = row.why_undefined, "-"
        lines.append(f"| {row.name} | {episodes} | {auc} | {ci} | {paper_text} |")
    return "\n".join(lines)


def plot_roc(aucs: Sequence[StatisticAuc], path, *, title: str = "") -> bool:
    """Saves the ROC curve of every statistic with a defined AUC to `path` (PNG); False (and
    no file) when none has one."""
    curves = [row for row in aucs if row.defined]
    if not curves:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(5.5, 5))
    for row in curves:
        fpr, tpr = roc_curve(row.scores, row.outcomes)
        style = "-" if row.name.endswith("early") else "--"  # early window solid, episode dashed
        axes.plot(fpr, tpr, linestyle=style, label=f"{row.name} (AUC {row.auc:.2f})")
    axes.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    axes.set(
        xlabel="false-positive rate (failures above threshold)",
        ylabel="true-positive rate (successes above threshold)",
        xlim=(0, 1),
        ylim=(0, 1.01),
        title=title or "Attention statistics as predictors of success",
    )
    axes.legend(loc="lower right", fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return True
