"""python -m knows_drake.train on a tiny recorded dataset: the loss falls, runs resume, and the
exported policy loads and acts."""

import numpy as np
import pytest

from knows_drake.policies.demos import demo_tasks, record_demonstrations
from knows_drake.policies.house_vla import HouseVlaPolicy, load_checkpoint
from knows_drake.policies.interface import Observation
from knows_drake.policies.training import TrainConfig, train
from knows_drake.train import main


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "demos"
    record_demonstrations(
        root, tasks=demo_tasks()[:1], episodes=2, image_size=32, max_steps=12,
        keep_failures=True, progress=False,
    )  # fmt: skip
    return root


def tiny(tiny_dataset, out, steps):
    return TrainConfig(
        data=tiny_dataset, out=out, steps=steps, batch_size=8, lr=3e-3, warmup=2, workers=0,
        checkpoint_every=5, log_every=5, width=32, layers=2, heads=4, kv_heads=2, chunk=4,
    )  # fmt: skip


def test_training_reduces_the_loss_and_exports_a_policy(tiny_dataset, tmp_path):
    summary = train(tiny(tiny_dataset, tmp_path / "run", 40), command="test", progress=False)
    assert summary["steps"] == 40 and summary["final_loss"] < 0.6 * summary["first_loss"]
    assert (tmp_path / "run" / "loss.png").stat().st_size > 0
    model, metadata = load_checkpoint(tmp_path / "run" / "policy")
    assert metadata["dataset_frames"] == 24 and len(metadata["dataset_fingerprint"]) == 64
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    chunk = HouseVlaPolicy(model).infer(Observation(image, image, np.zeros(8), demo_tasks()[0][2]))
    assert chunk.actions.shape == (4, 7)


def test_an_interrupted_run_resumes_where_it_stopped(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    train(tiny(tiny_dataset, out, 10), progress=False)
    first = (out / "loss.csv").read_text().splitlines()
    summary = train(tiny(tiny_dataset, out, 20), progress=False)
    again = (out / "loss.csv").read_text().splitlines()
    assert summary["steps"] == 20 and len(again) == 21 and again[:11] == first


def test_bad_arguments_get_a_one_line_error(tmp_path, capsys):
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--steps", "1"]) == 2
    assert "not a LeRobotDataset" in capsys.readouterr().err


def test_a_resumed_run_matches_an_uninterrupted_one(tiny_dataset, tmp_path):
    train(tiny(tiny_dataset, tmp_path / "straight", 20), progress=False)
    stopped = train(tiny(tiny_dataset, tmp_path / "resumed", 20), progress=False, stop_at=7)
    assert stopped["stopped_early"] and not (tmp_path / "resumed" / "policy").exists()
    train(tiny(tiny_dataset, tmp_path / "resumed", 20), progress=False)
    straight, resumed = ((tmp_path / n / "loss.csv").read_text() for n in ("straight", "resumed"))
    assert straight == resumed


def test_preloaded_chunks_match_lerobots_delta_timestamps(tiny_dataset):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig
    from knows_drake.policies.training import PreloadedFrames

    chunk = 4
    reference = LeRobotDataset(
        "knows-drake/expert-demos",
        root=tiny_dataset,
        delta_timestamps={"action": [i / 20 for i in range(chunk)]},
    )
    plain = LeRobotDataset("knows-drake/expert-demos", root=tiny_dataset)
    model = HouseVla(HouseVlaConfig.for_image_size(32, vocabulary=["<pad>", "<unk>"]))
    frames = PreloadedFrames(plain, model, chunk, torch.device("cpu"))
    indices = torch.tensor([0, 9, 10, 11, 12, 23])  # episode ends at 11 and 23
    batch = frames.batch(indices, torch.Generator().manual_seed(0), shift=0)
    for row, index in enumerate(indices.tolist()):
        expected = reference[index]
        np.testing.assert_array_equal(batch["action_is_pad"][row], expected["action_is_pad"])
        valid = ~expected["action_is_pad"]
        np.testing.assert_allclose(batch["action"][row][valid], expected["action"][valid])
        np.testing.assert_allclose(
            batch["observation.images.image"][row],
            expected["observation.images.image"],
            atol=0.5 / 255,
        )


def test_the_random_shift_translates_whole_images():
    import torch

    from knows_drake.policies.training import _shifted

    image = torch.arange(16 * 16, dtype=torch.float32).reshape(1, 1, 16, 16).repeat(64, 3, 1, 1)
    shifted = _shifted((image % 256).to(torch.uint8), 2, torch.Generator().manual_seed(0))
    original = (image % 256) / 255.0
    offsets = set()
    for b in range(64):  # each sample equals the original moved by one (dy, dx) in [-2, 2]^2
        matches = [
            (dy, dx)
            for dy in range(-2, 3)
            for dx in range(-2, 3)
            if torch.equal(
                shifted[b, :, 2:-2, 2:-2], original[b, :, 2 + dy : 14 + dy, 2 + dx : 14 + dx]
            )
        ]
        assert len(matches) == 1
        offsets.add(matches[0])
    assert len(offsets) > 10  # samples are shifted independently


def test_the_wrist_grid_is_a_training_option(tiny_dataset, tmp_path):
    import dataclasses

    config = dataclasses.replace(tiny(tiny_dataset, tmp_path / "run", 2), wrist_grid=16)
    train(config, progress=False)
    model, _ = load_checkpoint(tmp_path / "run" / "policy")
    assert (model.config.grid("wrist"), model.config.grid("agentview")) == (16, 16)
    with pytest.raises(ValueError, match="does not divide"):
        train(dataclasses.replace(config, out=tmp_path / "other", wrist_grid=5), progress=False)


def test_the_state_encoding_is_a_training_option(tiny_dataset, tmp_path):
    import dataclasses

    config = tiny(tiny_dataset, tmp_path / "run", 2)
    assert config.state_encoding == "rotation_6d"  # new checkpoints: the continuous features
    train(dataclasses.replace(config, state_encoding="axis_angle"), progress=False)
    model, _ = load_checkpoint(tmp_path / "run" / "policy")
    assert model.config.state_encoding == "axis_angle"
    assert model.state_projection.in_features == 8
    with pytest.raises(ValueError, match="state_encoding"):
        train(
            dataclasses.replace(config, out=tmp_path / "o", state_encoding="euler"), progress=False
        )


def test_a_run_can_fine_tune_a_trained_checkpoint(tiny_dataset, tmp_path):
    import dataclasses

    first = dataclasses.replace(tiny(tiny_dataset, tmp_path / "a", 5), state_encoding="axis_angle")
    train(first, progress=False)
    tuned = dataclasses.replace(
        tiny(tiny_dataset, tmp_path / "b", 5), init_from=str(tmp_path / "a" / "policy")
    )
    summary = train(tuned, progress=False)
    _, metadata = load_checkpoint(tmp_path / "b" / "policy")
    assert metadata["init_from"] == str(tmp_path / "a" / "policy")
    assert metadata["parent"]["dataset_fingerprint"] == metadata["dataset_fingerprint"]
    # It started where the first run ended, not from a fresh initialisation.
    assert summary["first_loss"] < float(
        (tmp_path / "a" / "loss.csv").read_text().splitlines()[1].split(",")[1]
    )
    with pytest.raises(ValueError, match="architecture differs"):
        train(dataclasses.replace(tuned, out=tmp_path / "c", width=64), progress=False)


def test_chunk_errors_break_the_training_loss_down(tiny_dataset, tmp_path):
    import torch

    from knows_drake.policies.training import PreloadedFrames, _loss, chunk_errors

    train(tiny(tiny_dataset, tmp_path / "run", 3), progress=False)
    model, _ = load_checkpoint(tmp_path / "run" / "policy")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = PreloadedFrames(
        LeRobotDataset("knows-drake/expert-demos", root=tiny_dataset), model, 4, "cpu"
    )
    errors = chunk_errors(model.eval(), frames, batch_size=5)  # batches that split episodes
    whole = frames.batch(torch.arange(len(frames)), torch.Generator().manual_seed(0), shift=0)
    with torch.no_grad():
        assert errors["l1"] == pytest.approx(_loss(model, whole).item(), rel=1e-5)
    assert errors["per_offset"].shape == (4, 7) and np.all(errors["per_offset"] >= 0)
    np.testing.assert_allclose(
        errors["label_size"], frames.actions.abs().mean(0).numpy(), rtol=1e-6
    )


@pytest.fixture(scope="module")
def second_dataset(tmp_path_factory):
    """Another task's tiny recording, like a second (e.g. DART-noisy) recording."""
    root = tmp_path_factory.mktemp("data2") / "demos"
    record_demonstrations(
        root, tasks=demo_tasks()[1:2], episodes=1, image_size=32, max_steps=10,
        keep_failures=True, progress=False,
    )  # fmt: skip
    return root


def test_several_recordings_train_as_one_dataset(tiny_dataset, second_dataset, tmp_path):
    import dataclasses

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.demos import fingerprint
    from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig
    from knows_drake.policies.training import PreloadedFrames

    both = [tiny_dataset, second_dataset]
    config = dataclasses.replace(tiny(tiny_dataset, tmp_path / "run", 3), data=both)
    train(config, progress=False)
    model, metadata = load_checkpoint(tmp_path / "run" / "policy")
    assert metadata["dataset_frames"] == 24 + 10 and metadata["dataset_episodes"] == 3
    assert [d["fingerprint"] for d in metadata["datasets"]] == [fingerprint(r) for r in both]
    assert metadata["dataset_fingerprint"] not in {fingerprint(r) for r in both}
    for _, _, instruction in demo_tasks()[:2]:  # both tasks' words are in the vocabulary
        assert all(t != 1 for t in model.tokenize([instruction])[0].tolist())  # 1: <unk>

    # A chunk that starts at the first recording's last frame stops there (padded), and the
    # second recording's frames come after the first's with their own actions.
    vla = HouseVla(HouseVlaConfig.for_image_size(32, vocabulary=["<pad>", "<unk>"]))
    plain = [LeRobotDataset("knows-drake/expert-demos", root=r) for r in both]
    frames = PreloadedFrames(plain, vla, 4, torch.device("cpu"))
    batch = frames.batch(torch.tensor([23, 24]), torch.Generator().manual_seed(0), shift=0)
    assert batch["action_is_pad"][0].tolist() == [False, True, True, True]
    np.testing.assert_allclose(batch["action"][1][0], plain[1][0]["action"])


def test_recordings_of_different_shapes_are_refused(tiny_dataset, tmp_path):
    import dataclasses

    small = tmp_path / "small"
    record_demonstrations(
        small, tasks=demo_tasks()[:1], episodes=1, image_size=16, max_steps=3,
        keep_failures=True, progress=False,
    )  # fmt: skip
    config = dataclasses.replace(
        tiny(tiny_dataset, tmp_path / "run", 1), data=[tiny_dataset, small]
    )
    with pytest.raises(ValueError, match="other image/state/action shapes"):
        train(config, progress=False)


def test_the_command_line_takes_several_recordings(tiny_dataset, second_dataset, tmp_path):
    out = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--data", str(second_dataset), "--out", str(out),
            "--steps", "2", "--batch-size", "4", "--width", "32", "--layers", "1",
            "--workers", "0", "--chunk", "4"]  # fmt: skip
    assert main(argv) == 0
    _, metadata = load_checkpoint(out / "policy")
    assert len(metadata["datasets"]) == 2 and "--data" in metadata["command"]
