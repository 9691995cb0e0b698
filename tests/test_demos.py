"""Expert demonstrations written as a LeRobotDataset, read back with lerobot's own loader."""

import json
import os

import numpy as np
import pytest

from knows_drake.policies.demos import demo_tasks, features, record_demonstrations


def test_the_demo_tasks_are_the_benchmarks_tasks_once_each():
    tasks = demo_tasks()
    assert len(tasks) == len({name for _, name, _ in tasks}) == 17  # 16 + the goal level II swap
    assert {suite for suite, _, _ in tasks} == {
        "libero_spatial", "libero_object", "libero_goal", "libero_10"
    }  # fmt: skip


def test_recorded_episodes_load_with_lerobot(tmp_path):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "demos"
    task = demo_tasks()[0]
    drawer = next(t for t in demo_tasks() if t[1].startswith("open_the_top_drawer"))
    stats = record_demonstrations(
        root, tasks=[task, drawer], episodes=2, image_size=32, max_steps=6, keep_failures=True,
        progress=False,
    )  # fmt: skip
    assert (stats.episodes_kept, stats.frames) == (2, 12)
    assert "drawer" in stats.skipped[drawer[1]]  # not pick-and-place: skipped, with the reason
    dataset = LeRobotDataset("knows-drake/expert-demos", root=root)
    assert (dataset.num_episodes, dataset.num_frames, dataset.fps) == (2, 12, 20)
    frame = dataset[7]
    for key, spec in features(32).items():
        shape = spec["shape"]
        expected = (shape[2], shape[0], shape[1]) if spec["dtype"] == "image" else shape
        assert tuple(frame[key].shape) == expected, key
    assert frame["task"] == task[2]
    assert float(frame["observation.images.image"].std()) > 0  # a rendered scene, not blank
    assert np.all(np.abs(frame["action"].numpy()) <= 1.0)
    record = json.loads((root / "knows_drake_demos.json").read_text())
    assert record["frames"] == 12 and len(record["fingerprint"]) == 64


def test_parallel_recording_writes_the_same_episodes(tmp_path):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    task = demo_tasks()[0]
    kwargs = dict(tasks=[task], episodes=2, image_size=32, max_steps=4, keep_failures=True)
    record_demonstrations(tmp_path / "serial", progress=False, **kwargs)
    record_demonstrations(tmp_path / "parallel", workers=2, progress=False, **kwargs)
    serial, parallel = (
        LeRobotDataset("knows-drake/expert-demos", root=tmp_path / name)
        for name in ("serial", "parallel")
    )
    assert serial.num_frames == parallel.num_frames == 8
    for index in (0, 5):
        for key in ("observation.images.image", "observation.state", "action"):
            np.testing.assert_array_equal(serial[index][key].numpy(), parallel[index][key].numpy())


def test_video_recording_decodes_close_to_the_png_one(tmp_path):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # Two shards, so that lerobot's aggregation has to join video files too.
    kwargs = dict(
        tasks=demo_tasks()[:1], episodes=2, image_size=32, max_steps=6, keep_failures=True,
        episodes_per_shard=1, progress=False,
    )  # fmt: skip
    record_demonstrations(tmp_path / "png", **kwargs)
    record_demonstrations(tmp_path / "video", video=True, **kwargs)
    png, video = (
        LeRobotDataset("knows-drake/expert-demos", root=tmp_path / name)
        for name in ("png", "video")
    )
    assert video.meta.video_keys == [
        "observation.images.image", "observation.images.wrist_image"
    ]  # fmt: skip
    assert video.num_frames == png.num_frames == 12
    for index in (0, 6, 11):  # both episodes' first frames, the second's last
        for key in video.meta.video_keys:
            error = (video[index][key] - png[index][key]).abs().mean()
            assert float(error) < 0.03, (index, key)  # lossy, yet the same images
        np.testing.assert_array_equal(video[index]["action"].numpy(), png[index]["action"].numpy())
    assert json.loads((tmp_path / "video" / "knows_drake_demos.json").read_text())["video"]


@pytest.mark.slow
def test_an_interrupted_recording_resumes_from_its_finished_shards(tmp_path, monkeypatch):
    import lerobot.datasets.aggregate as aggregate

    import knows_drake.policies.demos as demos

    task = demo_tasks()[0]
    kwargs = dict(tasks=[task], episodes=2, image_size=32, max_steps=4, keep_failures=True,
                  episodes_per_shard=1, progress=False)  # fmt: skip
    real_aggregate = aggregate.aggregate_datasets

    def killed(*args, aggr_root, **kw):
        aggr_root.mkdir(parents=True)  # a half-written dataset, as a kill would leave
        raise KeyboardInterrupt

    monkeypatch.setattr(aggregate, "aggregate_datasets", killed)
    root = tmp_path / "demos"
    with pytest.raises(KeyboardInterrupt):
        record_demonstrations(root, **kwargs)
    monkeypatch.setattr(aggregate, "aggregate_datasets", real_aggregate)
    rendered = []
    monkeypatch.setattr(demos, "record_episode", lambda *a: rendered.append(a) or (True, []))
    stats = record_demonstrations(root, **kwargs)  # the shards are reused: nothing re-rendered
    assert rendered == [] and (stats.episodes_kept, stats.frames) == (2, 8)
    assert json.loads((root / "knows_drake_demos.json").read_text())["frames"] == 8
    with pytest.raises(ValueError, match="exists"):  # a finished dataset is never overwritten
        record_demonstrations(root, **kwargs)


def test_sampled_layouts_are_reproducible_and_none_is_a_fixed_evaluation_layout():
    from knows_drake.policies.demos import reset_task_scene, task_scene

    suite, name, _ = demo_tasks()[0]
    scene, init_states = task_scene(suite, name, 32)

    def positions(episode, layouts):
        reset_task_scene(scene, init_states, episode, layouts)
        return np.array([pose.translation for pose in scene.object_poses().values()])

    first = positions(0, "sampled")
    np.testing.assert_array_equal(positions(0, "sampled"), first)
    assert np.abs(positions(1, "sampled") - first).max() > 0.01
    for episode in (0, 1, 30):  # LIBERO's fixed layouts, which evaluation uses
        assert np.abs(positions(episode, "libero") - first).max() > 0.01
    with pytest.raises(ValueError, match="layouts"):
        reset_task_scene(scene, init_states, 0, "random")


def test_action_noise_moves_the_arm_off_the_experts_path_but_labels_stay_clean():
    from knows_drake.policies.demos import record_episode

    suite, name, instruction = demo_tasks()[0]

    def episode(noise):
        _, frames = record_episode(suite, name, instruction, 0, 32, 12, "sampled", noise)
        states = np.array([f["observation.state"] for f in frames])
        actions = np.array([f["action"] for f in frames])
        return states, actions

    clean_states, clean_actions = episode(0.0)
    noisy_states, noisy_actions = episode(0.3)
    np.testing.assert_array_equal(noisy_states[0], clean_states[0])
    np.testing.assert_array_equal(noisy_actions[0], clean_actions[0])  # the expert's, unnoised
    assert np.abs(noisy_states[-1, :3] - clean_states[-1, :3]).max() > 0.003  # metres
    assert np.abs(noisy_actions).max() <= 1.0
    np.testing.assert_array_equal(episode(0.3)[0], noisy_states)  # seeded by the episode
    with pytest.raises(ValueError, match="action_noise"):
        record_demonstrations("unused", episodes=1, action_noise=-0.1, progress=False)
