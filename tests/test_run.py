"""`python -m knows_drake.run`: argument handling (fast) and one real episode (slow)."""

import subprocess
import sys

import pytest

from knows_drake.run import parse_args


def run_module(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "knows_drake.run", *args],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=cwd,
    )


def test_defaults_are_sensible():
    options = parse_args(["--level", "II"])
    assert (options.suite, options.task, options.level) == ("spatial", 0, "II")
    assert options.methods == ("no_cbf", "naive") and options.policy == "house"
    assert options.actions_per_chunk == 8  # the house VLA's default: its whole chunk
    assert options.episodes == (0, 1, 2, 3, 4)
    assert str(options.results_path) == "results/spatial_0_II.jsonl"
    assert parse_args(["--episodes", "10-12"]).episodes == (10, 11, 12)
    assert parse_args(["--episodes", "3,7"]).episodes == (3, 7)
    assert options.initial_normal == "separating"
    assert parse_args(["--initial-normal", "centre"]).initial_normal == "centre"
    assert options.attention_kernels == "sdpa"
    pi05 = ["--policy", "lerobot/pi05_libero_finetuned"]  # a hub id: parsed, not loaded
    assert parse_args([*pi05, "--attention-kernels", "eager"]).attention_kernels == "eager"
    assert options.compile_mode == "none"
    assert parse_args([*pi05, "--compile", "cudagraphs"]).compile_mode == "cudagraphs"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--suite", "kitchen"], "unknown suite 'kitchen'; choose one of spatial, object, goal"),
        (["--task", "4"], "task index 4 out of range; each suite has tasks 0-3"),
        (["--level", "IV"], "unknown level 'IV'; choose one of I, II, III"),
        (["--method", "magic"], "unknown method 'magic'"),
        (["--policy", "pi0"], "unknown policy 'pi0'; choose one of house, expert, idle, or give"),
        (["--actions-per-chunk", "0"], "--actions-per-chunk must be at least 1"),
        (["--episodes", "60"], "episodes must lie in 0-49"),
        (["--episodes", "a-b"], "give a count (5), a range (10-19) or a list"),
        (["--safelibero-root", "/nonexistent"], "is not a directory"),
        (["--solver", "quadprog"], "unknown solver 'quadprog'"),
        (["--initial-normal", "center"], "invalid choice: 'center'"),
        (["--attention-kernels", "eager"], "--attention-kernels applies to pi0.5 only"),
        (["--attention-kernels", "flash"], "invalid choice: 'flash'"),
        (["--policy", "expert", "--compile", "default"], "--compile applies to a VLA in this"),
        (["--compile", "inductor"], "invalid choice: 'inductor'"),
    ],
)
def test_bad_arguments_get_one_line_errors(args, message):
    out = run_module(*args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_one_episode_end_to_end_and_resume(tmp_path):
    results = tmp_path / "results.jsonl"
    args = ["--level", "II", "--episodes", "1", "--method", "naive", "--policy", "expert"]
    args += ["--results", str(results)]
    first = run_module(*args, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "naive          spatial/0     II    1" in first.stdout
    lines = results.read_text().splitlines()
    assert len(lines) == 1 and '"key": "spatial/0/II/0"' in lines[0]
    assert '"initial_normal": "separating"' in lines[0]  # the filter's setting is recorded
    again = run_module(*args, cwd=tmp_path)  # resumes: nothing left to run
    assert again.returncode == 0
    assert results.read_text().splitlines() == lines
    assert again.stdout.splitlines()[-2] == first.stdout.splitlines()[-2]


def test_a_stored_row_stands_for_an_episode_only_in_its_own_setting(tmp_path):
    """Resuming matches the whole setting: a row of another policy, of other weights behind
    the name "house", or of another filter start is not this episode's."""
    import dataclasses
    import json

    from knows_drake.benchmark.results import LEGACY_HOUSE_WEIGHTS, EpisodeResult, ResultsFile
    from knows_drake.evaluation import EvaluationOptions, result_setting

    row = {
        "key": "spatial/0/II/0", "method": "naive", "policy": "expert", "suite": "spatial",
        "task_index": 0, "level": "II", "episode": 0, "success": True,
        "collision_displacement": False, "collision_contact": False, "steps": 9,
        "first_displacement_step": None, "first_contact_step": None,
        "max_displacement_m": 0.0, "initial_normal": "separating",
    }  # fmt: skip
    house = {**row, "policy": "house", "actions_per_chunk": 8}  # written before the weights
    path = tmp_path / "results.jsonl"
    for r in (row, {**row, "policy": "idle"}, {**row, "initial_normal": None}, house):
        path.open("a").write(json.dumps(r) + "\n")
    finished = ResultsFile(path).finished()
    expert = EvaluationOptions(policy="expert", methods=("naive",))
    assert (result_setting("naive", expert), row["key"]) in finished
    assert len([k for k in finished if k[0].policy == "expert"]) == 2  # separating, centre
    shipped = result_setting("naive", EvaluationOptions(policy="house"))
    assert shipped.policy_weights != LEGACY_HOUSE_WEIGHTS  # the model shipped now is another
    assert (shipped, row["key"]) not in finished
    old = dataclasses.replace(shipped, policy_weights=LEGACY_HOUSE_WEIGHTS)
    assert (old, row["key"]) in finished
    assert EpisodeResult.from_json(json.dumps(house)).setting == old


@pytest.mark.slow
def test_the_default_policy_is_the_shipped_house_vla(tmp_path):
    results = tmp_path / "results.jsonl"
    out = run_module(
        "--level", "I", "--episodes", "1", "--method", "no_cbf", "--results", str(results),
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    line = results.read_text().splitlines()[0]
    assert '"policy": "house"' in line and '"error": ""' in line
    assert '"actions_per_chunk": 8' in line  # recorded: re-planning changes what a VLA does
    assert '"policy_weights": "876d0750b632"' in line  # which model "house" was


def test_knows_on_a_checkpoint_without_head_selection_is_refused_up_front(unselected_checkpoint):
    folder = unselected_checkpoint
    with pytest.raises(SystemExit):
        parse_args(["--policy", str(folder), "--method", "naive,knows"])
    assert parse_args(["--policy", str(folder), "--method", "naive"]).methods == ("naive",)
    given = parse_args(["--policy", str(folder), "--method", "knows", "--attention-unit", "1,0"])
    assert given.attention_unit == (1, 0)
    out = run_module("--policy", str(folder), "--method", "knows")
    assert out.returncode == 2 and "select_heads" in out.stderr and "Traceback" not in out.stderr
