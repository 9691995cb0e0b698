"""DAgger rounds: training layouts clear of evaluation's, and one short real round with the
shipped house VLA through the tracked_oracle filter, labelled by the scripted expert, read back
with lerobot's loader, resumed from its shards and trained on beside a demonstration."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from knows_drake.evaluation import dagger
from knows_drake.policies.scripted_expert import Phase


def test_training_layouts_are_reproducible_and_none_is_an_evaluation_layout():
    from knows_drake.benchmark.bddl import parse_bddl
    from knows_drake.benchmark.init_states import load_init_states
    from knows_drake.benchmark.safelibero_original import ROBOT_QPOS, StateLayout
    from knows_drake.benchmark.tasks import safelibero_task
    from knows_drake.sim.libero_setup import task_bddl_file, task_init_states_file

    task = safelibero_task("spatial", 0, "I")
    row = dagger.sampled_layout_row(task.libero_suite, task.name, 1000)
    np.testing.assert_array_equal(
        dagger.sampled_layout_row(task.libero_suite, task.name, 1000), row
    )
    other = dagger.sampled_layout_row(task.libero_suite, task.name, 1001)
    problem = parse_bddl(task_bddl_file(task.libero_suite, task.name))
    nq = StateLayout.for_state_size(problem, row.size).nq
    objects = slice(1 + ROBOT_QPOS, 1 + nq)  # the objects' (and fixtures') qpos
    assert np.abs(other[objects] - row[objects]).max() > 0.01
    # LIBERO's fixed layouts came from the same sampler, whose ranges are a few cm: the
    # nearest of the 50 is about 1 cm away, none is the same draw.
    for evaluation in load_init_states(task_init_states_file(task.libero_suite, task.name)):
        assert np.abs(evaluation[objects] - row[objects]).max() > 0.003
    (scenario,) = dagger.training_scenarios("spatial", 0, "II", [1000])
    assert scenario.key == "spatial/0/II/1000" and scenario.init_state is not None
    with pytest.raises(ValueError, match="evaluation"):
        dagger.training_scenarios("spatial", 0, "II", [49])


@pytest.mark.slow
def test_one_short_round_writes_expert_labels_that_load_resume_and_train(tmp_path, monkeypatch):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import lerobot.datasets.aggregate as aggregate
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.demos import demo_tasks, record_demonstrations
    from knows_drake.policies.training import TrainConfig, train

    root = tmp_path / "round"
    kwargs = dict(
        policy="house", methods=("tracked_oracle",), levels=("I",), tasks=(("spatial", 0),),
        episodes=1, max_steps=5, progress=False,
    )  # fmt: skip
    real_aggregate = aggregate.aggregate_datasets

    def killed(*args, aggr_root, **kw):
        aggr_root.mkdir(parents=True)  # a half-written dataset, as a kill would leave
        raise KeyboardInterrupt

    monkeypatch.setattr(aggregate, "aggregate_datasets", killed)
    with pytest.raises(KeyboardInterrupt):
        dagger.record_round(root, **kwargs)
    monkeypatch.setattr(aggregate, "aggregate_datasets", real_aggregate)

    def rerun(*args, **kw):
        raise AssertionError("a finished shard was recorded again")

    monkeypatch.setattr(dagger, "dagger_episode", rerun)
    summary = dagger.record_round(root, **kwargs)  # the finished shard is reused
    assert summary["cells"]["tracked_oracle/I"]["episodes"] == 1
    assert summary["cells"]["tracked_oracle/I"]["frames"] == 5
    assert summary["policy_weights"] == "876d0750b632"
    (row,) = [json.loads(line) for line in (root / dagger.RESULTS).read_text().splitlines()]
    assert (row["key"], row["method"], row["steps"], row["error"]) == (
        "spatial/0/I/1000", "tracked_oracle", 5, ""
    )  # fmt: skip

    dataset = LeRobotDataset(dagger.REPO_ID, root=root)
    assert (dataset.num_episodes, dataset.num_frames) == (1, 5)
    frames = [dataset[i] for i in range(5)]
    labels = np.array([f["action"].numpy() for f in frames])
    states = np.array([f["observation.state"].numpy() for f in frames])
    assert np.all(np.abs(labels) <= 1.0) and np.all(labels[:, 6] == -1.0)  # approaching, open
    assert np.abs(labels[:, :3]).max() > 0.5  # the expert heads for the bowl
    assert [int(f["expert.phase"]) for f in frames] == [Phase.APPROACH] * 5
    assert np.abs(states[-1, :3] - states[0, :3]).max() > 0.005  # the policy moved the arm
    assert frames[0]["task"] == demo_tasks()[0][2]
    assert float(frames[0]["observation.images.wrist_image"].std()) > 0
    with pytest.raises(ValueError, match="exists"):  # a finished round is never overwritten
        dagger.record_round(root, **kwargs)

    demos = tmp_path / "demos"
    record_demonstrations(
        demos, tasks=demo_tasks()[:1], episodes=1, image_size=128, max_steps=3,
        keep_failures=True, progress=False,
    )  # fmt: skip
    config = TrainConfig(
        data=[demos, root], out=tmp_path / "run", steps=2, batch_size=4, warmup=1, workers=0,
        width=32, layers=1, heads=2, kv_heads=1, chunk=4,
    )  # fmt: skip
    trained = train(config, progress=False)
    assert trained["steps"] == 2 and np.isfinite(trained["final_loss"])
    exported = json.loads((tmp_path / "run" / "policy" / "config.json").read_text())
    assert exported["metadata"]["dataset_frames"] == 3 + 5
