"""benchmarks/studies/release_points.py: where a policy first lets go after grasping."""

import numpy as np

from knows_drake.evaluation.studies import release_point, summary

BASKET = np.array([0.0, 0.3, 0.0])


def log(commands, path, lifts):
    steps = enumerate(zip(commands, path, lifts, strict=True), start=1)
    return [(step, gripper, p_WE, BASKET, lift) for step, (gripper, p_WE, lift) in steps]


def test_letting_go_of_a_carried_object_far_from_the_destination_is_premature():
    far, near = np.array([-0.1, 0.0, 0.25]), np.array([0.02, 0.28, 0.2])
    commands = [-1.0] * 3 + [1.0] * 10 + [-1.0] * 3
    lifts = [0.0] * 5 + [0.1] * 11  # lifted two steps after the grasp
    early = release_point(log(commands, [far] * 16, lifts))
    assert early["release_step"] == 14 and early["lifted"]
    assert early["release_distance_m"] == np.linalg.norm(far[:2] - BASKET[:2])
    assert early["premature_release"]
    placed = release_point(log(commands, [far] * 13 + [near] * 3, lifts))
    assert placed["release_step"] == 14 and not placed["premature_release"]
    assert placed["release_distance_m"] < 0.03


def test_opening_without_a_lifted_object_is_no_release():
    commands = [-1.0, 1.0, -1.0, -1.0]  # a failed grasp: it opens again, nothing lifted
    assert release_point(log(commands, [BASKET] * 4, [0.0, 0.0, 0.01, 0.0])) == dict(
        lifted=False, release_step=None, release_distance_m=None, premature_release=False
    )
    still_carrying = release_point(log([1.0] * 5, [BASKET] * 5, [0.1] * 5))
    assert still_carrying["release_step"] is None and still_carrying["lifted"]


def test_the_summary_counts_premature_releases_per_cell_and_method():
    row = dict(suite="object", task=1, level="I", method="naive", success=False)
    rows = [
        dict(row, lifted=True, release_distance_m=0.3, premature_release=True),
        dict(row, lifted=False, release_distance_m=None, premature_release=False),
        dict(row, method="no_cbf", success=True, lifted=True, release_distance_m=0.02,
             premature_release=False),
    ]  # fmt: skip
    text = summary(rows)
    assert "| object/1/I | naive | 2 | 0 | 1 | 1 | 1 | 0.30 |" in text
    assert "| object/1/I | no_cbf | 1 | 1 | 1 | 1 | 0 | 0.02 |" in text
