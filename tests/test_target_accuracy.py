"""The offline re-scoring of logged attention frames (knows_drake.evaluation.target_scoring,
which benchmarks/target_accuracy.py runs) agrees with the estimator itself and classifies its
decisions by what they do to the filter."""

import numpy as np
import pytest

from knows_drake.attention.target import FrameRecord, TargetEstimatorConfig
from knows_drake.evaluation.target_scoring import Setting, outcome, rates, replay


def frame(phase, bowl, plate, mug, areas=(0.02, 0.08, 0.02)):
    names = ("bowl", "plate", "mug")
    return {
        "phase": phase,
        "mass": dict(zip(names, (bowl, plate, mug), strict=True)),
        "area": dict(zip(names, areas, strict=True)),
    }


EPISODE = {
    "target_object": "bowl",
    "destination": "plate",
    "frames": [
        frame("reach", 0.30, 0.05, 0.05),
        frame("reach", 0.30, 0.05, 0.28),  # the mug draws level with the bowl this frame
        frame("reach", 0.05, 0.05, 0.40),
        frame("place", 0.05, 0.40, 0.05),
    ],
}


def test_outcomes_say_what_the_decision_does_to_the_filter():
    assert outcome("bowl", "bowl", "plate") == "correct"
    assert outcome("plate", "bowl", "plate") == "task_object"
    assert outcome("mug", "bowl", "plate") == "obstacle"
    assert outcome(None, "bowl", "plate") == "abstain"


def test_a_one_frame_window_follows_each_frame():
    config = TargetEstimatorConfig(window=1, beta=0.0, delta=0.1)
    assert [o for _, o in replay(EPISODE, config)] == ["correct", "abstain", "obstacle", "correct"]


def test_a_longer_window_smooths_and_the_margin_abstains():
    config = TargetEstimatorConfig(window=3, beta=0.0, delta=0.1)
    # frame 3: bowl 0.65 vs mug 0.73 -> relative margin 0.11: the mug (an obstacle) wins
    assert [o for _, o in replay(EPISODE, config)] == [
        "abstain", "abstain", "obstacle", "obstacle"
    ]  # fmt: skip
    config = TargetEstimatorConfig(window=3, beta=0.0, delta=0.0, min_frames=1)
    assert [o for _, o in replay(EPISODE, config)][:2] == ["correct", "correct"]


def test_replay_matches_the_estimator_on_the_same_records():
    from knows_drake.attention.target import densities, select_target, window_totals

    config = Setting(window=2, beta=-0.5, delta=0.2).config()
    records = [FrameRecord(f["mass"], f["area"]) for f in EPISODE["frames"]]
    expected = []
    for i in range(len(records)):
        window = records[max(0, i - 1) : i + 1]
        mass, area = window_totals(window)
        density = densities(mass, area, config.beta, config.min_area, len(window))
        target = select_target(density, config)[0] if len(window) >= 2 else None
        expected.append(target)
    decisions = replay(EPISODE, config)
    focus = ["bowl", "bowl", "bowl", "plate"]
    assert [o for _, o in decisions] == [
        outcome(t, f, "plate" if f == "bowl" else "bowl")
        for t, f in zip(expected, focus, strict=True)
    ]


def test_rates_split_by_phase():
    table = rates([EPISODE], TargetEstimatorConfig(window=1, beta=0.0, delta=0.1))
    assert table["reach"]["frames"] == 3 and table["place"]["frames"] == 1
    assert table["reach"]["correct"] == pytest.approx(1 / 3)
    assert table["place"]["correct"] == 1.0
    assert table["all"]["frames"] == 4
    assert np.isclose(
        sum(table["all"][k] for k in ("correct", "task_object", "obstacle", "abstain")), 1
    )
