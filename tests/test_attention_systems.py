"""The KNOWS attention blocks without a scene: the extractor passes grids of fresh chunks only;
the target estimator's outputs are the framework-free estimator's, the same before and after
its update at a tick, and it advances once per fresh grid."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from knows_drake.attention.target import AttentionTargetEstimator, TargetEstimatorConfig
from knows_drake.geometry import Ellipsoid
from knows_drake.perception import TrackedObject, TrackStatus
from knows_drake.policies.interface import ActionChunk
from knows_drake.systems.attention import AttentionExtractor, AttentionFrame, TargetEstimator
from knows_drake.systems.vla_policy import PolicyStep
from knows_drake.values import FrozenMapping
from tests.test_target_estimator import make_camera


def test_the_extractor_reads_fresh_chunks_only():
    seen = []
    extractor = AttentionExtractor(lambda chunk: seen.append(chunk) or np.full((2, 2), 0.25))
    context = extractor.CreateDefaultContext()
    port = extractor.GetInputPort("policy_step")
    port.FixValue(context, PolicyStep(None, 2))
    assert extractor.GetOutputPort("attention").Eval(context).grid is None and seen == []
    chunk = ActionChunk(np.zeros((4, 7)))
    port.FixValue(context, PolicyStep(chunk, 0))
    np.testing.assert_array_equal(extractor.GetOutputPort("attention").Eval(context).grid, 0.25)
    assert len(seen) == 1 and np.array_equal(seen[0].actions, chunk.actions)


def _tracks():
    return tuple(
        TrackedObject(name, TrackStatus.TRACKED, Ellipsoid.sphere(centre, 0.04), np.zeros(3))
        for name, centre in (("bowl", [-0.1, 0.0, 0.05]), ("plate", [0.12, 0.05, 0.02]))
    )


@pytest.mark.parametrize("fresh_every", [1, 2])
def test_the_estimator_block_matches_the_framework_free_estimator(fresh_every):
    camera = make_camera()
    config = TargetEstimatorConfig(window=3)
    builder = DiagramBuilder()
    block = builder.AddSystem(TargetEstimator(config, camera="agentview"))
    simulator = Simulator(builder.Build())
    block_context = block.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    block.GetInputPort("tracked_objects").FixValue(block_context, _tracks())
    block.GetInputPort("cameras").FixValue(block_context, FrozenMapping({"agentview": camera}))
    reference = AttentionTargetEstimator(config)
    rng = np.random.default_rng(0)
    block.GetInputPort("attention").FixValue(block_context, AttentionFrame(None))
    simulator.Initialize()  # leaves the t = 0 events pending
    for tick in range(6):
        fresh = tick % fresh_every == 0
        grid = rng.dirichlet(np.ones(256)).reshape(16, 16) if fresh else None
        block.GetInputPort("attention").FixValue(block_context, AttentionFrame(grid))
        simulator.AdvanceTo(tick * 0.05)  # stops before this tick's events
        before = block.GetOutputPort("target_estimate").Eval(block_context)
        labels = block.GetOutputPort("target_labels").Eval(block_context)
        if fresh:
            objects = {t.label: t.ellipsoid for t in _tracks()}
            expected = reference.update(grid, objects, camera)
            assert before.target == expected.target and before.frames == expected.frames
            assert before.density == pytest.approx(expected.density)
        assert labels == (() if before.target is None else (before.target,))
        simulator.AdvancePendingEvents()  # this tick's update; time stays at the tick
        after = block.GetOutputPort("target_estimate").Eval(block_context)
        assert after.frames == before.frames and after.target == before.target
