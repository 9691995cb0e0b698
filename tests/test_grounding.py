"""Grounding co-training: projected object labels, their recording, the model's grounding
readout beside an unchanged action path, and training that learns to locate objects."""

import os

import numpy as np
import pytest

from knows_drake.policies.demos import demo_tasks, record_demonstrations, reset_task_scene
from knows_drake.policies.grounding import (
    CAMERAS,
    GROUNDING_KEY,
    MAX_OBJECTS,
    grounding_labels,
    grounding_objects,
    recorded_grounding_objects,
    unflatten,
)
from knows_drake.sim.libero_setup import task_bddl_file

BOWL_TASK = demo_tasks()[0]  # pick up the black bowl between the plate and the ramekin ...


def test_the_objects_of_a_task_have_names_queries_and_roles():
    objects = grounding_objects(task_bddl_file(*BOWL_TASK[:2]))
    assert objects.names[:5] == (
        "akita_black_bowl_1", "akita_black_bowl_2", "cookies_1",
        "glazed_rim_porcelain_ramekin_1", "plate_1",
    )  # fmt: skip
    assert "main_table" not in objects.names and "flat_stove_1" in objects.names
    roles = dict(zip(objects.names, objects.roles, strict=True))
    assert roles["akita_black_bowl_1"] == "target" and roles["plate_1"] == "destination"
    assert roles["akita_black_bowl_2"] == roles["flat_stove_1"] == "distractor"
    assert objects.index("akita black bowl") == [0, 1]  # two bowls answer one query
    with pytest.raises(ValueError, match="no object called 'ketchup'"):
        objects.index("ketchup")


def test_projected_centres_land_on_their_objects_in_the_segmentation():
    from knows_drake.policies.demos import task_scene

    scene, init_states = task_scene(*BOWL_TASK[:2], 128)
    reset_task_scene(scene, init_states, 0, "sampled")
    objects = grounding_objects(task_bddl_file(*BOWL_TASK[:2]))
    labels = unflatten(grounding_labels(scene, objects))
    assert labels.shape == (MAX_OBJECTS, 2, 7)
    assert not labels[len(objects.names) :].any()  # padding past the task's objects
    in_view = 0
    for c, camera in enumerate(CAMERAS):
        segmentation = scene.segmentation(camera)
        for i, name in enumerate(objects.names):
            u, v, u_min, v_min, u_max, v_max, visible = labels[i, c]
            if not visible:
                continue
            in_view += 1
            assert u_min <= u <= u_max and v_min <= v <= v_max
            seen = scene.instance_names[segmentation[int(v * 128), int(u * 128)]]
            assert seen == name, (camera, name, seen)
            mask = segmentation == scene.instance_id(name)
            rows, cols = np.nonzero(mask)  # the box holds the object's pixels, give or take one
            assert rows.min() >= v_min * 128 - 1.5 and rows.max() <= v_max * 128 + 1.5
            assert cols.min() >= u_min * 128 - 1.5 and cols.max() <= u_max * 128 + 1.5
    assert in_view >= 10  # both cameras see most of the scene


@pytest.fixture(scope="module")
def grounded_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "grounded"
    record_demonstrations(
        root, tasks=[BOWL_TASK], episodes=2, image_size=32, max_steps=12, keep_failures=True,
        grounding=True, progress=False,
    )  # fmt: skip
    return root


def test_grounding_labels_round_trip_through_the_dataset(grounded_dataset):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.demos import task_scene

    dataset = LeRobotDataset("knows-drake/expert-demos", root=grounded_dataset)
    first = dataset[0][GROUNDING_KEY].numpy()
    assert first.shape == (MAX_OBJECTS * 2 * 7,)
    scene, init_states = task_scene(*BOWL_TASK[:2], 32)
    reset_task_scene(scene, init_states, 0)  # episode 0's layout, before its first step
    objects = grounding_objects(task_bddl_file(*BOWL_TASK[:2]))
    np.testing.assert_allclose(first, grounding_labels(scene, objects), atol=1e-6)
    assert recorded_grounding_objects(grounded_dataset) == {BOWL_TASK[2]: objects}
    later = unflatten(dataset[20][GROUNDING_KEY].numpy())
    assert not np.array_equal(later[:, 1], unflatten(first)[:, 1])  # the wrist camera moved


def test_a_recording_without_grounding_says_how_to_get_it(tmp_path):
    (tmp_path / "knows_drake_demos.json").write_text("{}")
    with pytest.raises(ValueError, match="--grounding"):
        recorded_grounding_objects(tmp_path)


def test_the_shift_moves_the_labels_with_the_pixels():
    import torch

    from knows_drake.policies.training import _shifted

    image = torch.zeros(16, 3, 20, 20, dtype=torch.uint8)
    image[:, :, 7, 11] = 255  # one bright pixel at row 7, column 11
    shifted, moved = _shifted(image, 3, torch.Generator().manual_seed(0), offsets=True)
    for b in range(16):
        row, col = np.unravel_index(int(shifted[b, 0].argmax()), (20, 20))
        assert (col, row) == (11 + moved[b, 0], 7 + moved[b, 1])
    assert len({tuple(m.tolist()) for m in moved}) > 4


def test_the_grounding_readout_leaves_the_action_path_unchanged():
    import torch

    from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig

    vocabulary = ["<pad>", "<unk>", "bowl", "plate"]
    config = HouseVlaConfig.for_image_size(32, width=32, layers=2, vocabulary=vocabulary)
    torch.manual_seed(0)
    plain = HouseVla(config).eval()
    torch.manual_seed(0)
    grounded = HouseVla(HouseVlaConfig(**{**config.__dict__, "grounding": True})).eval()
    images, state = torch.rand(2, 3, 32, 32), torch.randn(2, 8)
    words = plain.tokenize(["bowl plate", "plate"])
    with torch.no_grad():
        torch.testing.assert_close(
            plain(images, images, words, state), grounded(images, images, words, state),
            rtol=0, atol=0,
        )  # fmt: skip
        located = grounded.locate(images, images, grounded.query_ids(["bowl", "plate"]), state)
    assert located.shape == (2, 2, 7)
    with pytest.raises(ValueError, match="knows no object by the words"):
        grounded.query_ids(["purple elephant"])
    with pytest.raises(ValueError, match="no grounding readout"):
        plain.locate(images, images, words, state)


def test_a_grounding_model_starts_from_the_shipped_checkpoint_with_its_actions(tmp_path):
    import dataclasses

    import torch

    from knows_drake.policies.house_vla import (
        SHIPPED_CHECKPOINT,
        HouseVla,
        HouseVlaConfig,
        load_checkpoint,
        warm_start,
    )

    shipped, _ = load_checkpoint(SHIPPED_CHECKPOINT)  # still loads: grounding defaults off
    assert not shipped.config.grounding
    config = dataclasses.asdict(shipped.config) | {"grounding": True}
    grounded = HouseVla(HouseVlaConfig(**config))
    adapted = warm_start(grounded, SHIPPED_CHECKPOINT)
    assert sorted(adapted) == [
        "grounding_head.bias", "grounding_head.weight", "grounding_queries"
    ]  # fmt: skip
    size = shipped.config.image_size
    images, state = torch.rand(1, 3, size, size), torch.randn(1, 8)
    words = shipped.tokenize([BOWL_TASK[2]])
    with torch.no_grad():
        torch.testing.assert_close(
            grounded.eval()(images, images, words, state), shipped(images, images, words, state)
        )


def test_co_training_learns_to_locate_the_objects(grounded_dataset, tmp_path):
    from knows_drake.policies.house_vla import HouseVla, load_checkpoint
    from knows_drake.policies.training import (
        PreloadedFrames,
        TrainConfig,
        _datasets,
        grounding_accuracy,
        train,
    )

    config = TrainConfig(
        data=grounded_dataset, out=tmp_path / "run", steps=60, batch_size=8, lr=3e-3, warmup=2,
        workers=0, checkpoint_every=30, log_every=10, width=32, layers=2, heads=4, kv_heads=2,
        chunk=4, grounding_fraction=2.0, shift=1,
    )  # fmt: skip
    summary = train(config, progress=False)
    assert summary["final_grounding_loss"] < 0.6 * summary["first_grounding_loss"]
    # roles equally likely: 1 target, 1 destination and 5 distractors in this scene
    drawn = summary["grounding_roles_drawn"]
    assert drawn["target"] > 0.2 * sum(drawn.values()) and drawn["obstacle"] == 0
    header = (tmp_path / "run" / "loss.csv").read_text().splitlines()[0]
    assert header == "step,loss,grounding_loss,grounding_accuracy"
    model, metadata = load_checkpoint(tmp_path / "run" / "policy")
    assert model.config.grounding and "akita" in model.config.vocabulary
    assert BOWL_TASK[2] in metadata["grounding_objects"]
    objects = recorded_grounding_objects(grounded_dataset)
    frames = PreloadedFrames(_datasets(config), model, 4, "cpu", grounding=objects)
    trained = grounding_accuracy(model, frames)
    untrained = grounding_accuracy(HouseVla(model.config), frames)
    assert trained["samples"] == 24 * len(objects[BOWL_TASK[2]].names)
    assert trained["loss"] < 0.6 * untrained["loss"]
    assert trained["point_accuracy"] > untrained["point_accuracy"]
    assert set(trained["per_role"]) == {"target", "destination", "distractor"}


def test_grounding_needs_a_recording_with_labels(tmp_path):
    from knows_drake.policies.training import TrainConfig, train

    root = tmp_path / "plain"
    record_demonstrations(
        root, tasks=[BOWL_TASK], episodes=1, image_size=32, max_steps=3, keep_failures=True,
        progress=False,
    )  # fmt: skip
    config = TrainConfig(data=root, out=tmp_path / "run", steps=1, grounding_fraction=0.5)
    with pytest.raises(ValueError, match="record it with --grounding"):
        train(config, progress=False)


def test_the_action_path_is_the_computation_it_was_before_grounding():
    """forward against the action path written out as it was before the grounding readout,
    on the shipped checkpoint: the same tokens, positions, mask and layers, bit for bit."""
    import torch

    from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT, encode_state, load_checkpoint

    model, _ = load_checkpoint(SHIPPED_CHECKPOINT)
    config, size = model.config, model.config.image_size
    generator = torch.Generator().manual_seed(0)
    agentview, wrist = torch.rand(2, 2, 3, size, size, generator=generator)
    state = torch.randn(2, 8, generator=generator)
    words = model.tokenize([BOWL_TASK[2], "put the bowl on the stove"])
    with torch.no_grad():
        a = model.agentview_patches(agentview).flatten(2).transpose(1, 2)
        v = model.wrist_patches(wrist).flatten(2).transpose(1, 2)
        tokens = torch.cat(
            [
                a + model.camera_embedding[0],
                v + model.camera_embedding[1],
                model.word_embedding(words),
                model.state_projection(encode_state(state, config.state_encoding))[:, None],
                model.action_queries[None].expand(2, -1, -1),
            ],
            1,
        )
        positions = torch.arange(tokens.shape[1])
        mask = model.attention_mask(words)
        for layer in model.layers:
            tokens = layer(tokens, positions, mask)
        expected = model.action_head(model.final_norm(tokens[:, config.prefix_length :]))
        torch.testing.assert_close(model(agentview, wrist, words, state), expected, rtol=0, atol=0)
