"""benchmarks/safelibero_sweep.py: rows keep the policy's weights, the actions a VLA executed per
chunk and where the filter started its normals, so that runs at different settings neither
resume into each other nor share a table row."""

import json

from knows_drake.benchmark.results import LEGACY_HOUSE_WEIGHTS, row_setting
from knows_drake.benchmark.tables import contact_parts_table, level_table, policy_label, table

from .benchmark_scripts import load_script

main = load_script("safelibero_sweep.py").main

OLD = LEGACY_HOUSE_WEIGHTS


def actions_per_chunk(row):
    return row_setting(row).actions_per_chunk


def initial_normal(row):
    return row_setting(row).initial_normal


def row(policy="house", success=True, **extra):
    return {
        "key": "spatial/0/I/30", "method": "no_cbf", "policy": policy, "suite": "spatial",
        "task_index": 0, "level": "I", "episode": 30, "success": success, "collision": False,
        "safe_success": success, "collision_displacement": False, "collision_contact": False,
        "error": "", **extra,
    }  # fmt: skip


def test_rows_without_the_field_ran_the_house_vla_at_four():
    assert actions_per_chunk(row()) == 4  # written before the field existed
    assert actions_per_chunk(row(actions_per_chunk=8)) == 8
    assert actions_per_chunk(row(policy="expert")) is None
    assert actions_per_chunk(row(policy="expert", actions_per_chunk=None)) is None
    assert policy_label(row(actions_per_chunk=8)) == f"house@{OLD} x8"
    assert policy_label(row(policy="idle")) == "idle"


def test_rows_naming_the_shipped_model_without_weights_ran_the_one_shipped_then():
    old, new = row(actions_per_chunk=8), row(actions_per_chunk=8, policy_weights="3b3d1211b154")
    assert row_setting(old).policy_weights == OLD != row_setting(new).policy_weights
    assert policy_label(new) == "house@3b3d1211b154 x8"
    assert len(table([old, new]).splitlines()[2:]) == 2  # two models, two table rows
    assert row_setting(row(policy="expert")).policy_weights is None


def test_filtered_rows_without_the_field_started_along_the_centre_line():
    assert initial_normal(row()) is None  # no_cbf: no filter
    assert initial_normal(row(method="naive")) == "centre"  # written before the field existed
    assert initial_normal(row(method="naive", initial_normal="separating")) == "separating"
    old, new = row(method="naive", actions_per_chunk=8), row(method="naive", actions_per_chunk=8)
    new["initial_normal"] = "separating"
    assert policy_label(old) == f"house@{OLD} x8, centre normals"
    assert policy_label(new) == f"house@{OLD} x8"
    assert len(table([old, new]).splitlines()[2:]) == 2


def test_the_table_keeps_settings_apart(tmp_path, capsys):
    rows = [row(), row(success=False, actions_per_chunk=8)]
    lines = table(rows).splitlines()[2:]
    assert len(lines) == 2
    assert f"| house@{OLD} x4 | 1 | 100 |" in lines[0] and f"| house@{OLD} x8 | 1 | 0 |" in lines[1]
    results = tmp_path / "sweep.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["--table-only", "--results", str(results)]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(table(rows))
    assert out.endswith(contact_parts_table(rows))  # first contacts by robot part follow


def test_the_level_table_pools_cells_and_counts(tmp_path, capsys):
    other_cell = {"suite": "object", "task_index": 1, "key": "object/1/I/30"}
    rows = [
        row(actions_per_chunk=8),
        row(actions_per_chunk=8, success=False, collision=True, **other_cell),
        row(actions_per_chunk=8, level="II", error="boom"),  # errored: counted apart
        row(actions_per_chunk=8, method="naive", initial_normal="separating"),
    ]
    lines = level_table(rows).splitlines()[2:]
    assert lines == [
        f"| I | naive | house@{OLD} x8 | 1 | 1 | 100 | 0 | 100 | 1 | 0 | 0 |",
        f"| I | no_cbf | house@{OLD} x8 | 2 | 2 | 50 | 50 | 50 | 1 | 1 | 0 |",
        f"| II | no_cbf | house@{OLD} x8 | 1 | 0 | - | - | - | 0 | 0 | 1 |",
    ]
    results = tmp_path / "sweep.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["--table-only", "--by-level", "--results", str(results)]) == 0
    assert capsys.readouterr().out.strip().startswith(level_table(rows))


def test_a_bad_setting_is_refused(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="at least 1"):
        main(["--actions-per-chunk", "0", "--results", str(tmp_path / "r.jsonl")])


def test_knows_on_a_checkpoint_without_head_selection_stops_before_any_episode(
    unselected_checkpoint, tmp_path
):
    import pytest

    folder = unselected_checkpoint
    results = tmp_path / "r.jsonl"
    argv = ["--policy", str(folder), "--methods", "naive,knows", "--results", str(results)]
    with pytest.raises(SystemExit, match="has none; run python -m knows_drake.select"):
        main(argv)
    assert not results.exists()


def test_rows_record_the_robot_body():
    assert row_setting(row()).robot_body is None  # no_cbf: no filter
    assert row_setting(row(method="naive")).robot_body == "end_effector"  # before the field
    assert row_setting(row(method="naive", robot_body="arm")).robot_body == "arm"
    assert policy_label(row(method="naive", robot_body="arm")).endswith(", arm body")
    assert policy_label(row(method="naive")) == policy_label(row(method="naive", robot_body=None))


def test_rows_record_the_far_side_model():
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import result_setting

    assert row_setting(row(method="naive")).hidden_side is None  # no tracker
    # Before the field: the pooled outlier rejection, a setting of its own.
    assert row_setting(row(method="knows")).hidden_side == "visible_pooled"
    assert policy_label(row(method="knows")).endswith(", pooled-outlier fits")
    visible = policy_label(row(method="knows", hidden_side="visible"))
    assert "fits" not in visible and "far side" not in visible
    mirrored = row(method="knows", hidden_side="mirrored")
    assert row_setting(mirrored).hidden_side == "mirrored"
    assert policy_label(mirrored).endswith(", mirrored far side")
    options = EvaluationOptions(policy="expert", hidden_side="mirrored")
    assert result_setting("tracked_oracle", options).hidden_side == "mirrored"
    assert result_setting("naive", options).hidden_side is None


def test_rows_of_the_learned_segmenter_are_labelled_apart():
    simulator, learned = row(method="knows", segmenter="simulator"), row(method="knows")
    learned["segmenter"] = "learned:1cf4f1c19548"
    assert policy_label(learned) == policy_label(simulator) + ", learned:1cf4f1c19548 masks"
    assert policy_label(row(method="knows")) == policy_label(simulator)  # before the field


def test_rows_record_the_recovery_step():
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import result_setting

    assert row_setting(row()).recovery_step is None  # no_cbf: no filter
    assert row_setting(row(method="naive")).recovery_step == 0.0  # before the field: none
    assert row_setting(row(method="naive", recovery_step=0.0)) == row_setting(row(method="naive"))
    recovering = row(method="naive", recovery_step=0.003)
    assert row_setting(recovering) != row_setting(row(method="naive"))
    assert policy_label(recovering).endswith(", recovery 3 mm")
    options = EvaluationOptions(policy="expert", recovery_step=0.003)
    assert result_setting("tracked_oracle", options).recovery_step == 0.003
    assert result_setting("no_cbf", options).recovery_step is None


def test_contacts_are_counted_by_robot_part():
    rows = [
        row(
            method="naive",
            collision_contact=True,
            first_contact_robot_geom="robot0_link5_collision",
        ),
        row(
            method="naive",
            collision_contact=True,
            first_contact_robot_geom="gripper0_hand_collision",
        ),
        row(
            method="naive",
            collision_contact=True,
            first_contact_robot_geom="robot0_link5_collision",
        ),
        row(method="naive", collision_contact=False),
    ]
    (line,) = contact_parts_table(rows).splitlines()[2:]
    assert line.endswith("| 4 | 3 | hand 1, link5 2 |")


def test_run_takes_the_robot_body():
    from knows_drake.run import parse_args

    assert parse_args([]).robot_body == "end_effector"
    assert parse_args(["--robot-body", "arm"]).robot_body == "arm"


def test_rows_record_the_plant_model():
    from knows_drake.evaluation import EvaluationOptions
    from knows_drake.evaluation.runners import result_setting

    assert row_setting(row()).plant is None  # no_cbf: no filter
    assert row_setting(row(method="naive")).plant == "kinematic"  # before the field
    assert row_setting(row(method="naive", plant="kinematic")) == row_setting(row(method="naive"))
    osc = row(method="naive", plant="osc")
    assert row_setting(osc) != row_setting(row(method="naive"))
    assert policy_label(osc).endswith(", osc plant")
    options = EvaluationOptions(policy="expert", plant="osc")
    assert result_setting("knows", options).plant == "osc"
    assert result_setting("no_cbf", options).plant is None
