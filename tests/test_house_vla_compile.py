"""The house VLA's compiled inference (knows_drake.policies.house_vla_compiled): the static chunk
is the hooked eager forward, torch.compile on the CPU gives the eager actions and attention grid
(from the shipped checkpoint and from a tiny model), and what the capture cannot serve is
refused."""

import copy

import numpy as np
import pytest
import torch

from knows_drake.policies.compiled_calls import CompiledCallError
from knows_drake.policies.house_vla import HouseVla, HouseVlaPolicy, load_house_policy
from knows_drake.policies.interface import Observation
from tests.test_house_vla import INSTRUCTIONS, observation, tiny_config


def pair(mode: str, hooked=(0, 1)):
    torch.manual_seed(4)
    model = HouseVla(tiny_config())
    eager = HouseVlaPolicy(copy.deepcopy(model), hooked_layers=hooked)
    return HouseVlaPolicy(model, hooked_layers=hooked, compile_mode=mode), eager


def test_forward_with_layer_inputs_returns_what_the_hooks_keep():
    torch.manual_seed(2)
    policy = HouseVlaPolicy(HouseVla(tiny_config()), hooked_layers=(0, 1))
    chunk = policy.infer(observation(seed=3))
    inputs = policy._inputs(observation(seed=3))
    with torch.no_grad():
        actions, (first, second) = policy.model.forward_with_layer_inputs(*inputs, (1, 0))
    np.testing.assert_array_equal(actions[0].clamp(-1, 1).numpy(), chunk.actions)
    torch.testing.assert_close(first, chunk.layer_inputs[1], atol=0, rtol=0)
    torch.testing.assert_close(second, chunk.layer_inputs[0], atol=0, rtol=0)


def test_the_uncompiled_static_chunk_and_grid_are_the_eager_ones():
    static, eager = pair("uncompiled")
    assert static.warmup_s > 0 and static.compile_report["compile_mode"] == "uncompiled"
    for seed, instruction in ((0, INSTRUCTIONS[0]), (5, INSTRUCTIONS[1])):
        obs = observation(seed=seed, instruction=instruction)
        got, expected = static.infer(obs), eager.infer(obs)
        np.testing.assert_array_equal(got.actions, expected.actions)
        for part in ("vision", "grid", "action_queries"):
            assert getattr(got.layout, part) == getattr(expected.layout, part)
        assert sorted(got.layer_inputs) == [0, 1]
        for layer in (0, 1):
            torch.testing.assert_close(
                got.layer_inputs[layer], expected.layer_inputs[layer], atol=0, rtol=0
            )
            for head in (0, 3):
                for camera in ("agentview", "wrist"):
                    grid = static.attention_reader(layer, head, camera)(got, instruction)
                    reference = eager.attention_reader(layer, head, camera)(expected, instruction)
                    np.testing.assert_allclose(grid, reference, atol=1e-7, rtol=0)
                    assert grid.std() > 0
    assert static._captured == {}  # no hook was registered: the inputs came out of the function
    assert "1,3,wrist" in static.compile_report["extraction_warmup_s"]


def test_unknown_modes_cuda_graphs_on_the_cpu_and_other_shapes_are_refused():
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="compile_mode must be one of"):
        HouseVlaPolicy(HouseVla(tiny_config()), compile_mode="inductor")
    with pytest.raises(CompiledCallError, match="'cudagraphs' captures a CUDA graph.*\\['cpu'\\]"):
        HouseVlaPolicy(HouseVla(tiny_config()), compile_mode="cudagraphs")
    static, _ = pair("uncompiled", hooked=(1,))
    inputs = static._inputs(observation())
    doubled = [x.repeat(2, *([1] * (x.dim() - 1))) for x in inputs]
    with pytest.raises(
        CompiledCallError,
        match=r"house-VLA chunk was compiled \(mode 'uncompiled'\) for agent-view image "
        r"\(1, 3, 32, 32\) float32 on cpu; this call has \(2, 3, 32, 32\) float32 on cpu",
    ):
        static._compiled(doubled)
    with pytest.raises(ValueError, match="layer 0 is not hooked"):
        static.attention_reader(0, 0)
    read = static.attention_reader(1, 0)
    other = HouseVlaPolicy(HouseVla(tiny_config(chunk=2)), hooked_layers=(1,))
    with pytest.raises(ValueError, match="the chunk's layout .* is not this model's"):
        read(other.infer(observation()), INSTRUCTIONS[0])


@pytest.mark.slow  # torch.compile on the CPU: about 20-40 s cold
def test_the_compiled_shipped_policy_gives_the_eager_actions_and_attention_grid():
    compiled = load_house_policy(hooked_layers="all", compile_mode="default")
    eager = load_house_policy(hooked_layers="all")
    layer, head = eager.model.config.attention_layer, eager.model.config.attention_head
    read_compiled, read_eager = compiled.attention_reader(), eager.attention_reader()
    assert compiled.compile_report["extraction_warmup_s"][f"{layer},{head},agentview"] > 0
    size = eager.model.config.image_size
    rng = np.random.default_rng(7)
    for instruction in (
        "pick up the black bowl on the ramekin and place it on the plate",
        "pick up the bbq sauce and place it in the basket",
    ):
        image = lambda: rng.integers(0, 256, (size, size, 3), dtype=np.uint8)  # noqa: E731
        obs = Observation(image(), image(), rng.normal(size=8) * 0.3, instruction)
        got, expected = compiled.infer(obs), eager.infer(obs)
        np.testing.assert_allclose(got.actions, expected.actions, atol=1e-5, rtol=0)
        for index in range(len(eager.model.layers)):
            torch.testing.assert_close(
                got.layer_inputs[index], expected.layer_inputs[index], atol=1e-5, rtol=1e-5
            )
        grid = read_compiled(got, instruction)
        np.testing.assert_allclose(grid, read_eager(expected, instruction), atol=1e-6, rtol=0)
        assert grid.shape == (16, 16) and grid.std() > 0
    assert compiled._captured == {}
