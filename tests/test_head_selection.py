"""Head selection: masses per unit from ground-truth silhouettes, scores, the written unit."""

import json

import numpy as np
import pytest

from knows_drake.attention.head_selection import (
    HeadScores,
    leads,
    object_masses,
    task_phase,
    write_attention_unit,
)
from knows_drake.geometry import Ellipsoid
from tests.test_target_estimator import make_camera


def test_masses_weigh_each_units_grid_by_the_objects_coverage():
    camera = make_camera(p_WC=[0.0, -0.6, 0.6], target=(0.0, 0.0, 0.0), size=64)
    ball = Ellipsoid(np.zeros(3), np.eye(3), np.full(3, 0.1))  # about 9 px across
    grids = np.zeros((2, 3, 16, 16))
    grids[1, 2] = 1.0 / 256  # uniform: mass = the share of patches the ball covers
    grids[0, 1, 7:9, 7:9] = 0.25  # all on the image centre, where the ball is
    masses = object_masses(grids, {"ball": ball}, camera)["ball"]
    assert masses.shape == (2, 3)
    assert masses[0, 1] == pytest.approx(1.0, abs=1e-9)  # the centre patches are fully covered
    assert 0.01 < masses[1, 2] < 0.2 and masses[0, 0] == 0.0


def test_scores_pick_the_unit_with_most_mass_over_both_phases():
    scores = HeadScores(layers=2, heads=2)
    scores.add("agentview", "reach", np.array([[0.1, 0.2], [0.3, 0.0]]))
    scores.add("agentview", "place", np.array([[0.1, 0.6], [0.3, 0.0]]))
    assert scores.best("agentview") == (0, 1)
    np.testing.assert_allclose(scores.mean("agentview", "reach"), [[0.1, 0.2], [0.3, 0.0]])
    with pytest.raises(ValueError, match="phase"):
        scores.add("agentview", "carry", np.zeros((2, 2)))
    with pytest.raises(ValueError, match="no frames"):
        scores.mean("wrist")
    assert task_phase(0.93, 0.90) == "reach" and task_phase(0.95, 0.90) == "place"


def test_the_lead_criterion_prefers_a_unit_that_puts_the_object_first():
    """Unit (0, 0) gives the target more mass on average but spreads more on the plate; unit
    (0, 1) gives it less, yet more than any other object: the estimator's argmax needs that."""
    frames = [
        {"target": [[0.5, 0.2]], "plate": [[0.6, 0.1]]},
        {"target": [[0.5, 0.2]], "plate": [[0.6, 0.1]]},
        {"target": [[0.3, 0.2]], "plate": [[0.1, 0.1]]},
    ]
    scores = HeadScores(layers=1, heads=2)
    for frame in frames:
        masses = {name: np.array(mass) for name, mass in frame.items()}
        scores.add("agentview", "reach", masses["target"], leads(masses, "target"))
    assert scores.best("agentview") == (0, 0)
    assert scores.best("agentview", "lead") == (0, 1)
    np.testing.assert_allclose(scores.mean("agentview", criterion="lead"), [[1 / 3, 1.0]])
    assert set(scores.to_json()["lead"]) == {"agentview/reach"}
    alone = {"target": np.array([[0.0, 0.1]])}
    np.testing.assert_array_equal(leads(alone, "target"), [[1.0, 1.0]])  # nothing competes
    with pytest.raises(ValueError, match="criterion"):
        scores.mean("agentview", criterion="entropy")
    with pytest.raises(ValueError, match="no frames.*lead"):
        HeadScores(1, 2, sums={("wrist", "reach"): np.zeros((1, 2))}).mean("wrist", None, "lead")


def test_the_unit_is_written_into_the_checkpoint(tmp_path):
    from knows_drake.policies.house_vla import load_checkpoint, save_checkpoint
    from tests.test_vla_policy import tiny_policy

    policy, _ = tiny_policy()
    save_checkpoint(policy.model, tmp_path / "ckpt", command="test")
    write_attention_unit(tmp_path / "ckpt", 1, 3, mean_mass=0.4)
    model, metadata = load_checkpoint(tmp_path / "ckpt")
    assert (model.config.attention_layer, model.config.attention_head) == (1, 3)
    assert metadata["head_selection"] == {"mean_mass": 0.4} and metadata["command"] == "test"
    with pytest.raises(ValueError, match="no unit"):
        write_attention_unit(tmp_path / "ckpt", 2, 0)
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["config"]["layers"] == 2


@pytest.mark.slow
def test_scoring_runs_on_a_libero_episode(tmp_path):
    from knows_drake.policies.house_vla import save_checkpoint
    from knows_drake.select_heads import score_episodes
    from tests.test_vla_policy import tiny_policy

    policy, _ = tiny_policy(image_size=64)
    save_checkpoint(policy.model, tmp_path / "ckpt")
    scores, log = score_episodes(
        tmp_path / "ckpt",
        [("spatial", 0, "I")],
        [0],
        image_size=64,
        max_steps=5,
        actions_per_chunk=2,
    )
    assert log == [{"key": "spatial/0/I/0", "success": False, "error": ""}]
    assert scores.frames[("agentview", "reach")] == scores.frames[("wrist", "reach")] >= 2
    mass = scores.mean("agentview")
    assert mass.shape == (2, 4) and np.all(mass >= 0) and np.all(mass <= 1) and mass.max() > 0
    lead = scores.mean("agentview", criterion="lead")  # every object of the scene competed
    assert lead.shape == (2, 4) and np.all((lead >= 0) & (lead <= 1))
