"""benchmarks/compare_results.py: two sweeps' rows matched episode by episode."""

import json

import pytest

from .benchmark_scripts import load_script

compare = load_script("compare_results.py")


def _row(episode, method, success, *, body=None, error="", rotation=0.01):
    return {
        "key": f"spatial/0/II/{episode}", "method": method, "policy": "expert",
        "suite": "spatial", "task_index": 0, "level": "II", "episode": episode,
        "success": success, "collision": not success, "safe_success": success,
        "emergency_stops": 0, "error": error, "robot_body": body,
        "filter_added_rotation_mean": rotation, "filter_added_rotation_max": 2 * rotation,
    }  # fmt: skip


def test_only_episodes_of_both_files_and_the_same_setting_pair_up():
    before = [_row(e, "naive", False) for e in range(6)] + [_row(0, "naive", True, body="arm")]
    after = [_row(e, "naive", True) for e in range(4)]
    after.append(_row(4, "naive", True, error="crashed"))  # errored: not compared
    after.append(_row(1, "naive", False, body="arm"))  # no arm-body row of episode 1 before
    pairs = compare.matched(before, after)
    assert [(b["episode"], a["episode"]) for b, a in pairs] == [(0, 0), (1, 1), (2, 2), (3, 3)]
    table = compare.comparison_table(pairs)
    # 0 of 4 before against 4 of 4 after: Fisher's two-sided p = 2 / 70.
    assert "| II | naive | 4 | 0 / 4 (0.03) | 4 / 0 (0.03) | 0 / 4 |" in table
    assert "| 10.0 / 10.0 | 20.0 / 20.0 | 0 / 0 |" in table


def test_main_reads_two_files(tmp_path, capsys):
    for name, success in (("a.jsonl", False), ("b.jsonl", True)):
        (tmp_path / name).write_text(json.dumps(_row(0, "knows", success)) + "\n")
    assert (
        compare.main([str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl"), "--labels", "x,y"]) == 0
    )
    out = capsys.readouterr().out
    assert "1 matched episodes" in out and "SR x / y" in out


def test_across_pairs_rows_that_differ_only_in_that_setting():
    one = [_row(e, "knows", False) for e in range(3)]
    arm = [_row(e, "knows", True, body="arm") for e in range(3)]
    arm.append(_row(0, "knows", True, body="arm") | {"recovery_step": 0.003})  # differs twice
    assert compare.matched(one, arm) == []  # bodies never pair up by default
    pairs = compare.matched(one, arm, across="robot_body")
    assert [(b["episode"], a["robot_body"]) for b, a in pairs] == [(e, "arm") for e in range(3)]
    assert "| II | knows | 3 | 0 / 3 (0.10) |" in compare.comparison_table(pairs)
    with pytest.raises(ValueError, match="across must be one of"):
        compare.matched(one, arm, across="episode")
