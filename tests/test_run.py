"""`python -m knows_drake.run`: the main job and its argument errors."""

import subprocess
import sys


def run_module(*args):
    return subprocess.run(
        [sys.executable, "-m", "knows_drake.run", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_level_ii_runs_the_filter_demo():
    out = run_module("--level", "II", "--steps", "40")
    assert out.returncode == 0, out.stderr
    assert "0 emergency stops" in out.stdout
    assert "min h(obstacle)" in out.stdout


def test_bad_arguments_get_one_line_errors():
    unknown_level = run_module("--level", "IV")
    assert unknown_level.returncode == 2
    assert "unknown level 'IV'; choose one of I, II, III" in unknown_level.stderr
    assert "Traceback" not in unknown_level.stderr
    unknown_solver = run_module("--solver", "quadprog")
    assert unknown_solver.returncode == 2
    assert "unknown solver 'quadprog'" in unknown_solver.stderr
    assert "Traceback" not in unknown_solver.stderr
