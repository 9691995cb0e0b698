"""Each policy backend reads its own attention through Policy.attention_reader (pi0.5's is tested
in test_pi05.py): the house VLA from its hooked layer inputs, a policy server's client from the
grid the server sent."""

import numpy as np
import pytest
import torch

from knows_drake.attention.extraction import extract_grid
from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.interface import Observation, Policy
from knows_drake.policies.remote import RemotePolicy
from knows_drake.policies.server import PolicyServer

INSTRUCTION = "pick up the black bowl and place it on the plate"


def house_policy(hooked=(1,), layer=None, head=None):
    torch.manual_seed(0)
    config = HouseVlaConfig.for_image_size(
        32, width=32, layers=2, heads=4, kv_heads=2, chunk=4,
        vocabulary=["<pad>", "<unk>", *INSTRUCTION.split()],
        attention_layer=layer, attention_head=head,
    )  # fmt: skip
    return HouseVlaPolicy(HouseVla(config), hooked_layers=hooked)


def observation(seed=0):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    return Observation(image, image.copy(), rng.normal(size=8), INSTRUCTION)


def test_the_house_vla_reads_its_selected_unit_by_default():
    policy = house_policy(layer=1, head=2)
    assert isinstance(policy, Policy)
    chunk = policy.infer(observation())
    grid = policy.attention_reader()(chunk, INSTRUCTION)
    np.testing.assert_array_equal(grid, extract_grid(policy.model, chunk, INSTRUCTION, 1, 2))
    other = policy.attention_reader(1, 3)(chunk, INSTRUCTION)
    assert grid.shape == other.shape == (16, 16) and not np.array_equal(grid, other)
    wrist = policy.attention_reader(camera="wrist")(chunk, INSTRUCTION)
    assert wrist.shape == (8, 8)


@pytest.mark.parametrize(
    "make, call, message",
    [
        (dict(), dict(), "no attention unit: give layer and head"),
        (dict(), dict(layer=1), "no attention unit"),
        (dict(hooked=(0,)), dict(layer=1, head=0), r"layer 1 is not hooked; .* hooks \(0,\)"),
        (dict(), dict(layer=1, head=4), "no head 4"),
        (dict(), dict(layer=1, head=0, camera="top"), "unknown camera 'top'"),
    ],
)  # fmt: skip
def test_the_house_vla_reader_says_what_is_missing(make, call, message):
    with pytest.raises(ValueError, match=message):
        house_policy(**make).attention_reader(**call)


def test_a_remote_policy_reads_the_grid_its_server_sent():
    policy = house_policy(layer=1, head=2)
    with (
        PolicyServer(policy, attention_unit=(None, None)) as server,
        RemotePolicy(server.uri) as remote,
    ):
        chunk = remote.infer(observation(3))
        read = remote.attention_reader(layer=0, head=0)  # ignored: the server chose (1, 2)
        local = policy.infer(observation(3))
        np.testing.assert_allclose(
            read(chunk, INSTRUCTION), policy.attention_reader()(local, INSTRUCTION), atol=1e-12
        )
        with pytest.raises(ValueError, match="agent-view grid only"):
            remote.attention_reader(camera="wrist")
    with (
        PolicyServer(policy) as server,
        RemotePolicy(server.uri) as remote,
        pytest.raises(ValueError, match="sends no attention grid"),
    ):
        remote.attention_reader()


def test_a_server_refuses_an_attention_unit_its_policy_cannot_read():
    with pytest.raises(ValueError, match="no attention unit"):
        PolicyServer(house_policy(), attention_unit=(None, None))
