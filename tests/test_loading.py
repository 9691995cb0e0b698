"""Which VLA backend a name selects (knows_drake.policies.loading) and what the run command
makes of it."""

import json

import pytest

from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT
from knows_drake.policies.loading import load_vla, vla_kind
from knows_drake.run import parse_args


@pytest.fixture
def pi05_folder(tmp_path):
    folder = tmp_path / "pi05_libero"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"type": "pi05", "chunk_size": 50}))
    return folder


def test_names_select_their_backend(pi05_folder, tmp_path):
    assert vla_kind("house") == vla_kind(str(SHIPPED_CHECKPOINT)) == "house"
    assert vla_kind(str(pi05_folder)) == "pi05"
    assert vla_kind("lerobot/pi05_libero_finetuned") == "pi05"
    assert vla_kind("ws://localhost:8000") == "remote"
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text('{"type": "act"}')
    for name in ("expert", "idle", "pi0", str(tmp_path / "empty"), str(tmp_path / "other")):
        assert vla_kind(name) is None, name


def test_an_unknown_name_is_refused_with_the_accepted_forms():
    with pytest.raises(ValueError, match="hub id such as lerobot/pi05_libero_finetuned"):
        load_vla("pi0")


def test_the_shipped_house_vla_loads_with_every_layer_hooked():
    policy = load_vla("house")
    assert policy.hooked_layers == tuple(range(policy.model.config.layers))


def test_pi05_runs_get_their_defaults_and_knows_needs_a_unit(pi05_folder):
    options = parse_args(["--policy", str(pi05_folder), "--method", "no_cbf"])
    assert (options.actions_per_chunk, options.image_size) == (5, 224)
    options = parse_args(
        ["--policy", str(pi05_folder), "--method", "knows", "--attention-unit", "9,2",
         "--actions-per-chunk", "10", "--image-size", "256"]
    )  # fmt: skip
    assert options.attention_unit == (9, 2)
    assert (options.actions_per_chunk, options.image_size) == (10, 256)
    with pytest.raises(SystemExit):
        parse_args(["--policy", str(pi05_folder), "--method", "knows"])
    with pytest.raises(SystemExit):
        parse_args(["--policy", "house", "--attention-unit", "nine"])
    assert parse_args(["--policy", "house"]).image_size == 128


def test_the_velocity_ablation_is_a_method_that_needs_attention():
    assert parse_args(["--method", "knows,knows_static"]).methods == ("knows", "knows_static")
    with pytest.raises(SystemExit):
        parse_args(["--method", "knows_static", "--policy", "expert"])


def test_tracked_oracle_static_is_the_velocity_ablation_for_any_policy():
    from knows_drake.benchmark.scenarios import episode_scenarios
    from knows_drake.evaluation import EvaluationOptions, episode_runner

    assert parse_args(["--method", "tracked_oracle_static", "--policy", "expert"]).methods == (
        "tracked_oracle_static",
    )
    (scenario,) = episode_scenarios("spatial", 0, "III", episodes=(0,))
    options = EvaluationOptions(level="III", policy="expert", image_size=64)
    for method, velocity in (("tracked_oracle", True), ("tracked_oracle_static", False)):
        runner = episode_runner(method, scenario, options)
        assert runner.method == method
        qp_filter = runner.diagram.GetSubsystemByName("cbf_qp_filter")
        assert qp_filter.qp.config.use_obstacle_velocity is velocity
        # Both are privileged: the target is never one of the filter's obstacles.
        seen = []

        def first_step(step, scene, context, qp_filter=qp_filter, seen=seen):
            status = qp_filter.GetOutputPort("status").Eval(qp_filter.GetMyContextFromRoot(context))
            seen.append(status.obstacle_names)
            raise RuntimeError("enough")  # ends the episode, as errored

        result = runner.run(scenario, on_step=first_step)
        assert result.error == "RuntimeError: enough"
        assert seen[0] and scenario.target_object not in seen[0], seen
