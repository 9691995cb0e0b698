"""The results format: one JSON line per finished episode, the key that says which stored row
stands for an episode about to run, and the append-only file that holds them.

Rows written before a field existed are read with the value those rows ran with (the LEGACY_*
constants below), so old results files stay comparable with new ones. Depends on nothing else in
the project: the run command, the sweep, the tables and the notebooks all read rows through it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

# Policies that run no action chunks (every other policy name is a VLA).
UNCHUNKED_POLICIES = ("expert", "idle")
# What VLA rows written before they recorded `actions_per_chunk` executed per chunk.
LEGACY_ACTIONS_PER_CHUNK = 4
# The house-VLA weights that rows naming "house" ran before rows recorded `policy_weights`
# (benchmarks/RESULTS.md names the checkpoint).
LEGACY_HOUSE_WEIGHTS = "ad11b9ec2c7d"
# The robot body that filtered rows written before they recorded `robot_body` protected: the one
# end-effector ellipsoid.
LEGACY_ROBOT_BODY = "end_effector"
# What tracked rows written before they recorded `segmenter` read: the simulator's masks. The
# methods that track nothing (they record no segmenter):
LEGACY_SEGMENTER = "simulator"
# How tracked rows written before they recorded `hidden_side` made their t = 0 fits: the
# visible points alone, outliers rejected over all cameras' points pooled (since then, per
# camera); not a TrackerConfig.hidden_side that can be chosen.
LEGACY_HIDDEN_SIDE = "visible_pooled"
UNTRACKED_METHODS = ("no_cbf", "naive")


@dataclass(frozen=True)
class EpisodeResult:
    """One finished (or errored) episode; one JSON line in a results file."""

    key: str  # scenario key, e.g. "spatial/0/II/17"
    method: str
    policy: str
    suite: str
    task_index: int
    level: str
    episode: int
    success: bool
    collision_displacement: bool
    collision_contact: bool
    steps: int
    first_displacement_step: int | None
    first_contact_step: int | None
    max_displacement_m: float
    emergency_stops: int = 0
    filter_ms_median: float = float("nan")
    wall_s: float = 0.0
    error: str = ""  # non-empty: the episode could not be run to its end
    actions_per_chunk: int | None = None  # a VLA's actions executed per chunk; None: no chunks
    # Filtered methods: where each new obstacle's virtual normal started
    # (CbfQpConfig.initial_normal); None: no filter.
    initial_normal: str | None = None
    # House-VLA policies: their weights' sha256 (12 hex digits, loading.policy_weights), so that
    # rows of two models behind one name stay apart; None: the name identifies the policy.
    policy_weights: str | None = None
    # CollisionMonitor.first_contact_robot_geom; None: no contact, or a row from before the field.
    first_contact_robot_geom: str | None = None
    # Filtered methods: the rotation the filter added that the policy did not ask for
    # (knows_drake.cbf.actions.added_rotation) per control step [rad], mean and max over the
    # episode's steps, measured from the two actions so that any filter compares; NaN: no
    # filter, or a row from before the fields.
    filter_added_rotation_mean: float = float("nan")
    filter_added_rotation_max: float = float("nan")
    # Filtered methods: steps whose translation was re-solved with the rotation held
    # (FilterStatus.certificate "held_rotation" or "no_recovery"); None: no filter, or an
    # older row.
    filter_held_rotation_steps: int | None = None
    # Filtered methods: the robot body the filter protected (CbfQpConfig.robot_body); None: no
    # filter, or a row from before the field (LEGACY_ROBOT_BODY).
    robot_body: str | None = None
    # Tracked methods: whose masks the tracker read, "simulator" or "learned:<weights sha256,
    # 12 hex digits>"; None: no tracker, or a row from before the field (LEGACY_SEGMENTER).
    segmenter: str | None = None
    # Tracked methods: the tracker's model of the objects' far side (TrackerConfig.hidden_side);
    # None: no tracker, or a row from before the field (LEGACY_HIDDEN_SIDE).
    hidden_side: str | None = None
    # Filtered methods: the filter's recovery step inside the margin [m]
    # (CbfQpConfig.recovery_step); None: no filter, or a row from before the field (0).
    recovery_step: float | None = None
    # Filtered methods: the plant model the filter's certificate predicted steps with
    # (CbfQpConfig.plant); None: no filter, or a row from before the field ("kinematic").
    plant: str | None = None

    @property
    def setting(self) -> RowSetting:
        return row_setting(dataclasses.asdict(self))

    @property
    def collision(self) -> bool:
        """The level's rule: displacement for levels I and II, contact for level III."""
        return self.collision_contact if self.level == "III" else self.collision_displacement

    @property
    def first_collision_step(self) -> int | None:
        if self.level == "III":
            return self.first_contact_step
        return self.first_displacement_step

    @property
    def safe_success(self) -> bool:
        return self.success and not self.collision

    @property
    def errored(self) -> bool:
        return bool(self.error)

    def to_json(self) -> str:
        row = dataclasses.asdict(self)
        row.update(
            collision=self.collision,
            safe_success=self.safe_success,
            first_collision_step=self.first_collision_step,
        )
        return json.dumps({k: _json_number(v) for k, v in row.items()})

    @classmethod
    def from_json(cls, line: str) -> EpisodeResult:
        row = json.loads(line)
        names = {f.name for f in dataclasses.fields(cls)}
        values = {
            k: (float("nan") if v is None and k in _FLOAT_FIELDS else v)
            for k, v in row.items()
            if k in names
        }
        return cls(**values)


@dataclass(frozen=True)
class RowSetting:
    """What a stored row must share with an episode about to run to stand for it when a sweep
    resumes, and what keeps two rows of one cell apart in a table."""

    method: str
    policy: str
    policy_weights: str | None
    actions_per_chunk: int | None
    initial_normal: str | None
    robot_body: str | None = None
    segmenter: str | None = None
    hidden_side: str | None = None
    recovery_step: float | None = None
    plant: str | None = None


def row_setting(row: Mapping) -> RowSetting:
    """The setting of result row `row` (a dict as read from JSON). Fields that rows written
    before them lack (or hold as null) take the value those rows ran with: VLA rows executed
    LEGACY_ACTIONS_PER_CHUNK actions per chunk, filtered rows started their normals along the
    centre line, filtered rows protected LEGACY_ROBOT_BODY with no recovery step and the
    kinematic plant, tracked rows read LEGACY_SEGMENTER's masks and fitted LEGACY_HIDDEN_SIDE,
    and rows naming "house" ran LEGACY_HOUSE_WEIGHTS."""
    policy, method = row["policy"], row["method"]
    actions = row.get("actions_per_chunk")
    if actions is None and policy not in UNCHUNKED_POLICIES:
        actions = LEGACY_ACTIONS_PER_CHUNK
    normal = row.get("initial_normal")
    if normal is None and method != "no_cbf":
        normal = "centre"
    body = row.get("robot_body")
    if body is None and method != "no_cbf":
        body = LEGACY_ROBOT_BODY
    segmenter = row.get("segmenter")
    if segmenter is None and method not in UNTRACKED_METHODS:
        segmenter = LEGACY_SEGMENTER
    hidden_side = row.get("hidden_side")
    if hidden_side is None and method not in UNTRACKED_METHODS:
        hidden_side = LEGACY_HIDDEN_SIDE
    recovery = row.get("recovery_step")
    if recovery is None and method != "no_cbf":
        recovery = 0.0
    plant = row.get("plant")
    if plant is None and method != "no_cbf":
        plant = "kinematic"
    return RowSetting(
        method, policy, recorded_policy_weights(row), actions, normal, body, segmenter,
        hidden_side, recovery, plant,
    )  # fmt: skip


def recorded_policy_weights(row: Mapping) -> str | None:
    """The weights a result row ran: its `policy_weights` field, or for rows written before
    the field that name "house", LEGACY_HOUSE_WEIGHTS."""
    weights = row.get("policy_weights")
    if weights is None and row["policy"] == "house":
        return LEGACY_HOUSE_WEIGHTS
    return weights


# Float fields that JSON holds as null when they are NaN.
_FLOAT_FIELDS = ("filter_ms_median", "filter_added_rotation_mean", "filter_added_rotation_max")


def _json_number(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


class ResultsFile:
    """Append-only JSON lines, one per finished episode, flushed to disk as each one ends so
    that a sweep that dies keeps what it finished; a re-run skips the episodes it finished in
    the same setting (RowSetting: method, policy, its weights, actions per chunk, normals,
    robot body)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def results(self) -> list[EpisodeResult]:
        if not self.path.exists():
            return []
        lines = self.path.read_text().splitlines()
        rows = []
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                rows.append(EpisodeResult.from_json(line))
            except (json.JSONDecodeError, TypeError) as error:
                if number == len(lines):  # the last line, cut off by a crash: that episode reruns
                    break
                raise ValueError(f"{self.path}:{number}: not a result line ({error})") from None
        return rows

    def finished(self) -> Mapping[tuple[RowSetting, str], EpisodeResult]:
        """(setting, scenario key) -> the row that finished it."""
        return {(r.setting, r.key): r for r in self.results()}

    def append(self, result: EpisodeResult) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(result.to_json() + "\n")
            f.flush()
            os.fsync(f.fileno())
