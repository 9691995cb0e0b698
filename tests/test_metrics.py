import dataclasses
import math

import numpy as np
import pytest

from knows_drake.benchmark.metrics import (
    CollisionMonitor,
    episode_result,
    format_summary,
    summarize,
)
from knows_drake.benchmark.results import EpisodeResult, ResultsFile


def result(
    level="II", episode=0, success=True, displaced=False, touched=False, method="naive", error=""
):
    monitor = CollisionMonitor(("mug", "pedestal"), "mug", np.zeros(3))
    monitor.update(5, [0.002, 0, 0] if displaced else [0.0005, 0, 0], ["mug"] if touched else [])
    return episode_result(
        key=f"spatial/0/{level}/{episode}",
        method=method,
        policy="expert",
        suite="spatial",
        task_index=0,
        level=level,
        episode=episode,
        success=success,
        monitor=monitor,
        steps=10,
        error=error,
    )


def test_displacement_rule_is_l1_over_one_millimetre():
    monitor = CollisionMonitor(("mug",), "mug", np.array([0.1, 0.2, 0.3]))
    monitor.update(1, [0.1004, 0.2004, 0.3], [])  # 0.8 mm in L1: not a collision
    assert monitor.first_displacement_step is None
    monitor.update(2, [0.1004, 0.2004, 0.3003], [])  # 1.1 mm
    monitor.update(3, [0.2, 0.2, 0.3], [])
    assert monitor.first_displacement_step == 2
    assert monitor.max_displacement_m == pytest.approx(0.1)


def test_contact_rule_counts_only_obstacles():
    monitor = CollisionMonitor(("mug", "box_base_1"), "mug", np.zeros(3))
    monitor.update(1, np.zeros(3), ["akita_black_bowl_1"])
    assert monitor.first_contact_step is None
    monitor.update(2, np.zeros(3), ["box_base_1"])
    assert monitor.first_contact_step == 2
    assert monitor.first_contact_robot_geom is None  # not given


def test_contact_rule_names_the_robot_geom_that_touched_first():
    monitor = CollisionMonitor(("mug",), "mug", np.zeros(3))
    monitor.update(1, np.zeros(3), ["plate", "mug"], ["gripper0_finger1", "robot0_link5"])
    monitor.update(2, np.zeros(3), ["mug"], ["gripper0_hand"])  # later contacts don't replace it
    assert (monitor.first_contact_step, monitor.first_contact_robot_geom) == (1, "robot0_link5")
    with pytest.raises(ValueError, match="one per contact"):
        CollisionMonitor(("mug",), "mug", np.zeros(3)).update(1, np.zeros(3), ["mug"], [])


def test_level_decides_the_collision_rule_and_safe_success():
    assert result("II", displaced=True).collision and not result("II", touched=True).collision
    assert result("III", touched=True).collision and not result("III", displaced=True).collision
    assert result("I").safe_success and not result("I", displaced=True).safe_success
    assert result("III", touched=True).first_collision_step == 5


def test_summary_rates_and_errored_episodes():
    results = [
        result(episode=0),
        result(episode=1, displaced=True),
        result(episode=2, success=False),
        result(episode=3, error="RuntimeError: boom"),
    ]
    (summary,) = summarize(results)
    assert summary.episodes == 3 and summary.errored == 1
    assert summary.success_rate == pytest.approx(200 / 3)
    assert summary.collision_rate == pytest.approx(100 / 3)
    assert summary.safe_success_rate == pytest.approx(100 / 3)
    table = format_summary([summary])
    assert "spatial/0" in table and "1 errored" in table
    # A long method name widens its column instead of pushing the row's numbers out of line.
    (long,) = summarize([result(method="tracked_oracle_static")])
    lines = format_summary([summary, long]).splitlines()
    assert len({line.index("spatial/0") for line in lines[2:]}) == 1
    assert lines[0].index("task") == lines[2].index("spatial/0")


def test_results_file_round_trips_and_survives_a_cut_last_line(tmp_path):
    path = tmp_path / "results.jsonl"
    results_file = ResultsFile(path)
    first, second = result(episode=0), result(episode=1, touched=True)
    results_file.append(first)
    results_file.append(second)
    with open(path, "a") as f:
        f.write('{"key": "spatial/0/II/2", "meth')  # a crash while writing
    loaded = results_file.results()
    assert [r.key for r in loaded] == [first.key, second.key]
    assert loaded[1].to_json() == second.to_json()
    assert math.isnan(loaded[0].filter_ms_median)
    expected = {(r.setting, r.key) for r in (first, second)}
    assert set(results_file.finished()) == expected


def test_corrupt_line_in_the_middle_is_an_error(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text("not json\n" + result().to_json() + "\n")
    with pytest.raises(ValueError, match="results.jsonl:1"):
        ResultsFile(path).results()


def test_json_line_has_the_derived_fields():
    import json

    row = json.loads(result("III", touched=True).to_json())
    assert row["collision"] is True and row["safe_success"] is False
    assert row["first_collision_step"] == 5 and row["filter_ms_median"] is None
    assert EpisodeResult.from_json(json.dumps(row)).collision


def test_rows_record_the_rotation_the_filter_added():
    import json

    base = result()
    assert math.isnan(base.filter_added_rotation_mean) and base.filter_held_rotation_steps is None
    row = json.loads(base.to_json())
    assert row["filter_added_rotation_mean"] is None and row["filter_added_rotation_max"] is None
    loaded = EpisodeResult.from_json(json.dumps(row))
    assert math.isnan(loaded.filter_added_rotation_mean)
    # A row written before the fields existed still loads.
    for name in ("filter_added_rotation_mean", "filter_added_rotation_max"):
        del row[name]
    del row["filter_held_rotation_steps"]
    assert math.isnan(EpisodeResult.from_json(json.dumps(row)).filter_added_rotation_max)
    filtered = dataclasses.replace(
        base,
        filter_added_rotation_mean=0.01,
        filter_added_rotation_max=0.1,
        filter_held_rotation_steps=3,
    )
    again = EpisodeResult.from_json(filtered.to_json())
    assert again.filter_added_rotation_max == 0.1 and again.filter_held_rotation_steps == 3
