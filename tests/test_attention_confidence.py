"""Attention as a confidence signal: the per-episode statistics, the ROC AUC and its bootstrap
interval (knows_drake.evaluation.confidence_scoring), and the watch-only diagram that records
attention in episodes another method controls (MakeSafeLiberoDiagram's passive_attention)."""

import itertools
import json
import math

import numpy as np
import pytest

from knows_drake.evaluation.confidence_scoring import (
    STATISTIC_NAMES,
    bootstrap_auc_ci,
    early_frames,
    early_window_end,
    episode_statistics,
    normalised_entropy,
    plot_roc,
    roc_auc,
    roc_curve,
    statistic_aucs,
    table,
    window_density,
)

from .benchmark_scripts import load_script


def brute_force_auc(scores, outcomes):
    """Every (success, failure) pair: 1 when the success scores higher, 1/2 on a tie."""
    pairs = [
        1.0 if s > f else 0.5 if s == f else 0.0
        for (s, ok), (f, bad) in itertools.product(zip(scores, outcomes, strict=True), repeat=2)
        if ok and not bad
    ]
    return sum(pairs) / len(pairs)


def test_auc_of_a_hand_counted_example():
    # successes 0.9 and 0.7 against failures 0.8, 0.6, 0.5: 0.9 beats 3, 0.7 beats 2 -> 5 / 6
    assert roc_auc([0.9, 0.8, 0.7, 0.6, 0.5], [True, False, True, False, False]) == 5 / 6
    # a tie counts half: (1 vs 1) 0.5 + (1 vs 0) 1 -> 0.75
    assert roc_auc([1.0, 1.0, 0.0], [True, False, False]) == 0.75
    assert roc_auc([0.0, 1.0], [True, False]) == 0.0  # a perfect predictor of failure


def test_auc_matches_pair_counting_with_many_ties(rng):
    for _ in range(20):
        n = int(rng.integers(2, 40))
        scores = rng.integers(0, 5, n).astype(float)  # few values: many ties
        outcomes = rng.random(n) < 0.4
        if outcomes.all() or not outcomes.any():
            continue
        assert roc_auc(scores, outcomes) == pytest.approx(brute_force_auc(scores, outcomes))


def test_auc_is_undefined_without_both_outcomes_and_rejects_bad_input():
    assert math.isnan(roc_auc([0.1, 0.2], [True, True]))
    assert math.isnan(roc_auc([0.1, 0.2], [False, False]))
    with pytest.raises(ValueError, match="finite"):
        roc_auc([0.1, math.nan], [True, False])
    with pytest.raises(ValueError, match="booleans"):
        roc_auc([0.1, 0.2], [1, 0])
    with pytest.raises(ValueError, match="one length"):
        roc_auc([0.1, 0.2, 0.3], [True, False])


def test_the_roc_curve_runs_corner_to_corner_and_its_area_is_the_auc(rng):
    scores = rng.integers(0, 6, 30).astype(float)
    outcomes = rng.random(30) < 0.5
    fpr, tpr = roc_curve(scores, outcomes)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0, 0, 1, 1)
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    area = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))  # ties: the diagonal, half
    assert area == pytest.approx(roc_auc(scores, outcomes))
    with pytest.raises(ValueError, match="both"):
        roc_curve([0.1, 0.2], [True, True])


def test_the_bootstrap_interval_holds_the_estimate_and_is_seeded(rng):
    scores = rng.normal(size=60)
    outcomes = scores + rng.normal(scale=1.0, size=60) > 0
    auc = roc_auc(scores, outcomes)
    low, high, used = bootstrap_auc_ci(scores, outcomes, resamples=500, seed=3)
    assert low <= auc <= high and 0 <= low < high <= 1 and used == 500
    assert bootstrap_auc_ci(scores, outcomes, resamples=500, seed=3) == (low, high, used)
    assert bootstrap_auc_ci(scores, outcomes, resamples=500, seed=4) != (low, high, used)
    # stratified: every resample keeps one success and one failure, so always AUC 1 here
    assert bootstrap_auc_ci([0.2, 0.8], [False, True], resamples=200, seed=0) == (1.0, 1.0, 200)
    assert bootstrap_auc_ci([0.2, 0.8], [True, True], resamples=50)[2] == 0
    with pytest.raises(ValueError, match="level"):
        bootstrap_auc_ci(scores, outcomes, level=95)


def test_the_early_window_ends_at_the_first_grasp_or_the_first_third():
    assert early_window_end(300, None) == 100  # never grasped: the first third
    assert early_window_end(300, 61) == 60  # grasped first: the steps before the grasp
    assert early_window_end(300, 150) == 100  # grasped later: the first third is earlier
    assert early_window_end(150, 80) == 50  # a short (successful) episode: a third of its steps
    record = {"steps": 30, "first_grasp_step": 9, "frames": [{"step": s} for s in (1, 5, 8, 9)]}
    assert [f["step"] for f in early_frames(record)] == [1, 5, 8]
    record["first_grasp_step"] = None
    assert [f["step"] for f in early_frames(record)] == [1, 5, 8, 9]
    assert early_window_end(300, 80, max_steps=48) == 48  # one cap for every episode
    assert early_window_end(90, 20, max_steps=48) == 19
    assert [f["step"] for f in early_frames(record, max_steps=5)] == [1, 5]
    with pytest.raises(ValueError, match="steps"):
        early_window_end(-1, None)
    with pytest.raises(ValueError, match="max_steps"):
        early_window_end(9, None, max_steps=-1)


def test_normalised_entropy_is_one_for_uniform_and_zero_for_one_hot():
    assert normalised_entropy(np.full((16, 16), 0.5 / 256)) == pytest.approx(1.0)  # any scale
    one_hot = np.zeros((16, 16))
    one_hot[3, 7] = 0.8
    assert normalised_entropy(one_hot) == 0.0
    two = np.zeros((4, 4))
    two[0, :2] = 0.25
    assert normalised_entropy(two) == pytest.approx(math.log(2) / math.log(16))
    assert math.isnan(normalised_entropy(np.zeros((4, 4))))
    assert math.isnan(normalised_entropy(np.array([[0.5, -0.1]])))


def frame(step, bowl, plate, areas=(0.04, 0.16), entropy=0.5):
    return {
        "step": step,
        "mass": {"bowl": bowl, "plate": plate},
        "area": {"bowl": areas[0], "plate": areas[1]},
        "entropy": entropy,
    }


def episode(success, frames, steps=9, grasp=None, destination="plate"):
    return {
        "key": "object/3/I/0", "target_object": "bowl", "destination": destination,
        "success": success, "error": "", "steps": steps, "first_grasp_step": grasp,
        "frames": frames,
    }  # fmt: skip


def test_episode_statistics_by_hand():
    record = episode(
        True,
        [frame(1, 0.4, 0.1, entropy=0.2), frame(3, 0.2, 0.1, entropy=0.4), frame(5, 0.0, 0.5)],
        steps=9,
        grasp=5,
    )
    stats = episode_statistics(record, beta=-0.5)
    assert set(stats) == set(STATISTIC_NAMES)
    assert stats["target mass, early"] == pytest.approx(0.3)  # steps 1 and 3 (<= 3, < 5)
    assert stats["target density, early"] == pytest.approx(0.3 * 0.04**-0.5)
    assert stats["target mass, episode"] == pytest.approx(0.2)
    assert stats["entropy, early"] == pytest.approx(0.3)
    assert stats["entropy, episode"] == pytest.approx((0.2 + 0.4 + 0.5) / 3)
    assert stats["destination density, episode"] == pytest.approx(0.7 / 3 * 0.16**-0.5)
    # an object absent from a frame adds no mass there; never tracked: no statistic at all
    assert window_density([frame(1, 0.3, 0.1), {"step": 2, "mass": {}, "area": {}}], "bowl", 0) == (
        pytest.approx(0.15)
    )
    assert math.isnan(window_density([frame(1, 0.3, 0.1)], "table", 0))
    assert math.isnan(episode_statistics(episode(True, []))["target mass, episode"])


def test_aucs_leave_out_episodes_without_the_statistic_and_say_when_undefined(tmp_path):
    records = [
        episode(True, [frame(1, 0.5, 0.1)]),
        episode(True, [frame(1, 0.4, 0.1)]),
        episode(False, [frame(1, 0.1, 0.3)]),
        episode(False, [frame(1, 0.3, 0.3)], destination="kitchen_table"),  # a fixture
        episode(False, []),  # no attention frame at all
        {**episode(True, [frame(1, 0.0, 0.0)]), "error": "RuntimeError: boom"},  # left out
    ]
    by_name = {row.name: row for row in statistic_aucs(records, resamples=200)}
    mass = by_name["target mass, episode"]
    assert (mass.successes, mass.failures, mass.missing) == (2, 2, 1)
    assert mass.auc == 1.0 and mass.low <= 1.0 <= mass.high
    assert by_name["destination density, episode"].missing == 2
    assert "| target mass, episode | 4 (2 / 2), 1 without | 1.00 |" in table(by_name.values())
    assert plot_roc(by_name.values(), tmp_path / "roc.png")
    assert (tmp_path / "roc.png").read_bytes()[:4] == b"\x89PNG"

    all_succeeded = statistic_aucs([episode(True, [frame(1, 0.5, 0.1)])] * 3, resamples=10)
    assert not any(row.defined for row in all_succeeded)
    assert all_succeeded[0].why_undefined == "undefined: all 3 episodes succeeded"
    assert "undefined: all 3 episodes succeeded" in table(all_succeeded)
    assert not plot_roc(all_succeeded, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
    assert statistic_aucs([], resamples=10)[0].why_undefined == "no episode has it"


def test_the_benchmark_rescores_a_results_file(tmp_path, capsys):
    main = load_script("attention_confidence.py").main

    results = tmp_path / "confidence.jsonl"
    records = [episode(i % 2 == 0, [frame(1, 0.1 + 0.1 * (i % 3), 0.2)]) for i in range(6)]
    results.write_text("".join(json.dumps({**r, "drive": "naive"}) + "\n" for r in records))
    assert main(["--results", str(results), "--table-only", "--resamples", "50"]) == 0
    out = capsys.readouterr().out
    assert "6 episodes (3 succeeded, 3 failed" in out and "| target mass, early |" in out
    assert results.with_suffix(".png").is_file()


@pytest.mark.slow
def test_watching_attention_leaves_naive_and_no_cbf_control_unchanged():
    """A tiny random house VLA drives a few steps of one episode under Naive and No CBF, with
    and without passive_attention: the same actions and end-effector path, and the tracker,
    extractor and estimator feed only each other and the diagram's exports."""
    from knows_drake.benchmark.ground_truth import libero_filter_config
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation import EpisodeRunner
    from knows_drake.systems.vla_policy import VlaPolicy
    from tests.test_knows_diagram import _grid
    from tests.test_vla_policy import tiny_policy

    (scenario,) = episode_scenarios("spatial", 0, "II", episodes=(0,))
    scene = make_scene(scenario, image_size=64)
    policy, _ = tiny_policy(image_size=64, chunk=4)
    observers = {"ellipsoid_tracker", "attention_extractor", "target_estimator"}

    def drive(method, passive):
        block = VlaPolicy(policy, scenario.instruction, actions_per_chunk=2)
        kwargs = {"filter_config": libero_filter_config()} if method == "naive" else {}
        diagram = MakeSafeLiberoDiagram(
            method, scene, block, passive_attention=passive,
            read_grid=lambda chunk: _grid(policy, chunk, scenario.instruction), **kwargs,
        )  # fmt: skip
        if passive:
            for (to_system, _), (from_system, _) in diagram.connection_map().items():
                if from_system.get_name() in observers:
                    assert to_system.get_name() in observers, to_system.get_name()
        policy_system = diagram.GetSubsystemByName("policy")
        path, frames = [], []

        def on_step(step, scene, context):
            action = policy_system.GetOutputPort("action").Eval(
                policy_system.GetMyContextFromRoot(context)
            )
            path.append((np.array(action), scene.X_WE().translation.copy()))
            if passive:
                frames.append(diagram.GetOutputPort("target_estimate").Eval(context))
            if step == 6:
                raise StopIteration

        result = EpisodeRunner(method, diagram, scene, "house").run(scenario, on_step=on_step)
        assert "StopIteration" in result.error
        return path, frames

    for method in ("naive", "no_cbf"):
        plain, _ = drive(method, passive=False)
        watched, estimates = drive(method, passive=True)
        assert len(plain) == len(watched) == 6
        for (action, p_WE), (watched_action, watched_p_WE) in zip(plain, watched, strict=True):
            np.testing.assert_array_equal(action, watched_action)
            np.testing.assert_array_equal(p_WE, watched_p_WE)
        assert any(estimate.frame_mass for estimate in estimates)  # attention was recorded
    with pytest.raises(ValueError, match="passive_attention"):
        MakeSafeLiberoDiagram(
            "knows", scene, VlaPolicy(policy, scenario.instruction), passive_attention=True
        )


@pytest.mark.slow
def test_a_tracked_method_watches_with_its_own_tracker():
    """tracked_oracle with passive_attention: the estimator reads the method's tracker and
    feeds only the diagram's exports; the filter's obstacles still come from what it spares."""
    from knows_drake.benchmark.ground_truth import libero_filter_config
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.systems.vla_policy import VlaPolicy
    from tests.test_vla_policy import tiny_policy

    (scenario,) = episode_scenarios("spatial", 0, "II", episodes=(0,))
    scene = make_scene(scenario, image_size=64)
    policy, _ = tiny_policy(image_size=64, chunk=4)
    diagram = MakeSafeLiberoDiagram(
        "tracked_oracle", scene, VlaPolicy(policy, scenario.instruction),
        filter_config=libero_filter_config(), passive_attention=True,
        read_grid=lambda chunk: np.zeros((8, 8)),
    )  # fmt: skip
    sources = {}
    for (to_system, to_port), (from_system, _) in diagram.connection_map().items():
        name = to_system.get_input_port(to_port).get_name()
        sources.setdefault(to_system.get_name(), {})[name] = from_system.get_name()
        if from_system.get_name() in ("attention_extractor", "target_estimator"):
            assert to_system.get_name() == "target_estimator"
    assert sources["target_estimator"]["tracked_objects"] == "ellipsoid_tracker"
    assert sources["cbf_qp_filter"]["obstacles"] == "tracked_obstacles"
    assert "excluded_labels" not in sources["tracked_obstacles"]
    assert diagram.HasOutputPort("target_estimate") and diagram.HasOutputPort("attention")
