"""The policy server (openpi's websocket protocol), its client backend and the codec.

The interop tests drive our server with openpi's own client, `openpi-client` 0.1.2; it pins
numpy < 2, so it is installed without its dependencies (they skip without it):
    pip install msgpack websockets dm-tree && pip install --no-deps openpi-client==0.1.2
"""

import contextlib
import os
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import torch

from knows_drake.attention.extraction import extract_grid
from knows_drake.policies.chunking import ChunkExecutor
from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.interface import Observation
from knows_drake.policies.remote import (
    PolicyRejectedError,
    PolicyServerError,
    RemoteActionChunk,
    RemotePolicy,
)
from knows_drake.policies.server import PolicyServer
from knows_drake.policies.server import main as server_main
from knows_drake.policies.wire import CodecError, packb, unpackb

INSTRUCTION = "pick up the black bowl and place it on the plate"
LAYER, HEAD = 1, 3


def tiny_policy(seed=0):
    torch.manual_seed(seed)
    config = HouseVlaConfig.for_image_size(
        32, width=32, layers=2, heads=4, kv_heads=2, chunk=4,
        vocabulary=["<pad>", "<unk>", *INSTRUCTION.split()],
    )  # fmt: skip
    model = HouseVla(config)
    with torch.no_grad():  # large action-head weights: actions differ visibly between frames
        model.action_head.weight.mul_(5.0)
    return HouseVlaPolicy(model, hooked_layers=(LAYER,))


def observation(seed, size=32):
    rng = np.random.default_rng(seed)
    agentview = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return Observation(agentview, wrist, rng.normal(size=8), INSTRUCTION)


def libero_request(obs):
    """As openpi's examples/libero/main.py builds it (state float64 from np.concatenate)."""
    return {
        "observation/image": obs.agentview_rgb,
        "observation/wrist_image": obs.wrist_rgb,
        "observation/state": obs.state.astype(np.float64),
        "prompt": obs.instruction,
    }


class Recording:
    """Wraps a policy; counts resets, and can block inference until released."""

    def __init__(self, policy):
        self.policy, self.chunk_length, self.model = policy, policy.chunk_length, policy.model
        self.resets = 0
        self.gate = threading.Event()
        self.gate.set()

    def reset(self):
        self.resets += 1
        self.policy.reset()

    def infer(self, obs):
        self.gate.wait(10)
        return self.policy.infer(obs)

    def attention_reader(self, layer=None, head=None, camera="agentview"):
        return self.policy.attention_reader(layer, head, camera)


@contextlib.contextmanager
def serving(policy, **options):
    server = PolicyServer(policy, attention_unit=(LAYER, HEAD), **options)
    server.start()
    try:
        yield server
    finally:
        if isinstance(policy, Recording):
            policy.gate.set()
        server.stop()


@pytest.fixture(scope="module")
def policy():
    return tiny_policy()


def local(policy, obs):
    chunk = policy.infer(obs)
    return chunk.actions, extract_grid(policy.model, chunk, obs.instruction, LAYER, HEAD)


# ------------------------------------------------------------------ (e) the codec


def test_the_codec_round_trips_dtypes_and_shapes():
    rng = np.random.default_rng(1)
    values = {
        "f32": rng.normal(size=(2, 3)).astype(np.float32),
        "f64_fortran": np.asfortranarray(rng.normal(size=(3, 4))),
        "f64_big_endian": rng.normal(size=5).astype(">f8"),
        "f16": np.arange(4, dtype=np.float16),
        "u8": rng.integers(0, 256, (4, 5, 3), dtype=np.uint8),
        "i64_strided": np.arange(20, dtype=np.int64)[::3],
        "bool": np.array([True, False]),
        "empty": np.zeros((0, 7)),
        "scalar_array": np.array(2.5),
        "str": np.array(["ab", "c"]),
        "np_scalars": [np.float32(1.5), np.int16(-3), np.bool_(True)],
        "plain": {"prompt": "pick", "n": 3, "x": [1.0, None, b"raw"]},
    }
    decoded = unpackb(packb(values))
    for key in ("f32", "f64_fortran", "f64_big_endian", "f16", "u8", "i64_strided", "bool"):
        assert decoded[key].dtype == values[key].dtype and decoded[key].shape == values[key].shape
        np.testing.assert_array_equal(decoded[key], values[key])
    assert decoded["empty"].shape == (0, 7) and decoded["scalar_array"].shape == ()
    np.testing.assert_array_equal(decoded["str"], values["str"])
    assert [type(v) for v in decoded["np_scalars"]] == [np.float32, np.int16, np.bool_]
    assert decoded["plain"] == values["plain"]
    assert decoded["u8"].flags.writeable


def test_the_codec_refuses_object_structured_and_complex_arrays():
    for bad in (
        np.array([{"a": 1}, None], dtype=object),
        np.zeros(2, dtype=[("x", "f4"), ("y", "i4")]),
        np.zeros(2, dtype=np.complex64),
    ):
        with pytest.raises(CodecError, match="not supported"):
            packb({"value": bad})
    with pytest.raises(CodecError, match="cannot encode"):
        packb({"value": object()})

    # and on the way in: hand-made frames claiming such dtypes, or not adding up
    def frame(dtype, shape, data):
        array = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
        return msgpack.packb({"a": array})

    for data, match in (
        (frame("|O", [1], b"\0" * 8), "not supported"),
        (frame("|V8", [1], b"\0" * 8), "not supported"),
        (frame("(2,)<f8", [1], b"\0" * 16), "not supported"),
        (frame("<f8", [3], b"\0" * 16), "do not hold"),
        (frame("<f8", [-2], b""), "non-negative"),
        (frame("no such", [1], b"\0"), "dtype"),
        (b"\xc1 not msgpack", "not a msgpack message"),
    ):
        with pytest.raises(CodecError, match=match):
            unpackb(data)


def test_the_codec_speaks_openpi_msgpack_numpy():
    msgpack_numpy = pytest.importorskip(
        "openpi_client.msgpack_numpy",
        reason="openpi-client not installed (pip install --no-deps openpi-client==0.1.2)",
    )
    value = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.int32(7), "p": "x"}
    for there, back in ((packb, msgpack_numpy.unpackb), (msgpack_numpy.packb, unpackb)):
        decoded = back(there(value))
        np.testing.assert_array_equal(decoded["a"], value["a"])
        assert decoded["a"].dtype == np.float32 and decoded["s"] == 7 and decoded["p"] == "x"
    assert packb(value) == msgpack_numpy.packb(value)  # byte for byte


# ------------------------------------------------------------------ (a) openpi's client


# openpi's client calls websockets' connect() bare, which websockets >= 17.1 deprecates
@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
def test_openpi_client_round_trip(policy):
    websocket_client_policy = pytest.importorskip(
        "openpi_client.websocket_client_policy",
        reason="openpi-client not installed (pip install --no-deps openpi-client==0.1.2)",
    )
    with serving(policy) as server:
        client = websocket_client_policy.WebsocketClientPolicy(host=server.host, port=server.port)
        metadata = client.get_server_metadata()
        assert metadata["chunk_length"] == 4 and metadata["image_size"] == [32, 32]
        assert metadata["attention_grid"] is True
        for seed in (0, 1):
            obs = observation(seed)
            reply = client.infer(libero_request(obs))
            actions, grid = local(policy, obs)
            assert reply["actions"].shape == (4, 7) and reply["actions"].dtype == np.float64
            np.testing.assert_array_equal(reply["actions"], actions)
            assert reply["attention_grid"].shape == (16, 16)
            np.testing.assert_allclose(reply["attention_grid"], grid, rtol=0, atol=1e-12)
            assert reply["server_timing"]["infer_ms"] > 0
        bad = libero_request(observation(2)) | {"observation/state": np.zeros(7)}
        with pytest.raises(RuntimeError, match=r"'observation/state' must have shape \(8,\)"):
            client.infer(bad)
        np.testing.assert_array_equal(  # the same connection goes on
            client.infer(libero_request(observation(0)))["actions"],
            local(policy, observation(0))[0],
        )
        client._ws.close()  # openpi's client has no close()


# ------------------------------------------------------------------ (b) our client


def test_remote_policy_gives_the_local_chunks(policy):
    recording = Recording(policy)
    with serving(recording) as server, RemotePolicy(server.uri, timeout_s=10) as remote:
        assert remote.chunk_length == 4 and remote.metadata["server"] == "knows_drake"
        remote.reset()
        assert recording.resets == 1
        for seed in (3, 4):
            obs = observation(seed)
            chunk = remote.infer(obs)
            actions, grid = local(policy, obs)
            assert isinstance(chunk, RemoteActionChunk)
            np.testing.assert_array_equal(chunk.actions, actions)
            np.testing.assert_allclose(chunk.attention_grid, grid, rtol=0, atol=1e-12)
            assert remote.last_attention_grid is chunk.attention_grid
            assert remote.attention_reader()(chunk, obs.instruction) is chunk.attention_grid
            assert chunk.layer_inputs == {} and chunk.layout is None
        # receding horizon over the wire: one inference per 3 steps, the local actions
        executor = ChunkExecutor(remote, actions_per_chunk=3)
        taken = [executor.act(observation(5))[0] for _ in range(3)]
        np.testing.assert_array_equal(np.array(taken), local(policy, observation(5))[0][:3])
        assert recording.resets == 2  # the executor's reset reached the server


def test_a_server_without_attention_sends_actions_only(policy):
    with PolicyServer(policy) as server, RemotePolicy(server.uri) as remote:
        chunk = remote.infer(observation(0))
        assert chunk.attention_grid is None and remote.last_attention_grid is None
        with pytest.raises(ValueError, match="no attention grid"):
            remote.attention_reader()


# ------------------------------------------------------------------ (c) malformed requests


def test_malformed_requests_get_a_reason_and_the_server_goes_on(policy):
    from websockets.sync.client import connect

    good = libero_request(observation(0))
    image = good["observation/image"]
    cases = [
        (packb(good | {"observation/image": image.astype(np.float32)}), "uint8 (H, W, 3)"),
        (packb(good | {"observation/wrist_image": image[..., :2]}), "uint8 (H, W, 3)"),
        (packb(good | {"observation/image": image[:16]}), "must be 32 x 32 px"),
        (packb({k: v for k, v in good.items() if k != "prompt"}), "missing key(s) ['prompt']"),
        (packb(good | {"observation/state": np.full(8, np.nan)}), "must be finite"),
        (packb(good | {"observation/state": np.zeros(8, np.int64)}), "must be a float array"),
        (packb(good | {"observation/state": [0.0] * 8}), "must be a float array"),
        (packb(good | {"prompt": b"bytes"}), "'prompt' must be a string"),
        (packb([1, 2]), "must be a msgpack map"),
        (packb({"control": "explode"}), "unknown control"),
        (b"\xc1\xc1 not msgpack", "not a msgpack message"),
        ("a text frame", "expected a binary"),
        (
            msgpack.packb(
                {
                    "observation/image": {
                        b"__ndarray__": True,
                        b"data": b"",
                        b"dtype": "|O",
                        b"shape": [0],
                    }
                }  # fmt: skip
            ),
            "not supported",
        ),
    ]
    with serving(policy) as server, connect(server.uri, max_size=None) as connection:
        unpackb(connection.recv(timeout=5))  # metadata
        for frame, reason in cases:
            connection.send(frame)
            reply = connection.recv(timeout=5)
            assert isinstance(reply, str) and reply.startswith("bad request: "), reply
            assert reason in reply, (reason, reply)
        connection.send(packb(good))
        actions = unpackb(connection.recv(timeout=5))["actions"]
        np.testing.assert_array_equal(actions, local(policy, observation(0))[0])
    with serving(policy) as server, RemotePolicy(server.uri) as remote:  # our client's error
        bad = Observation(image[:16, :16], image[:16, :16], np.zeros(8), INSTRUCTION)
        with pytest.raises(PolicyRejectedError, match="must be 32 x 32 px"):
            remote.infer(bad)
        remote.infer(observation(0))  # the connection survived


def test_a_failing_policy_is_reported_and_the_server_goes_on(policy):
    class Flaky(Recording):
        def infer(self, obs):
            if obs.instruction == "fail":
                raise RuntimeError("boom")
            return super().infer(obs)

    with serving(Flaky(policy)) as server, RemotePolicy(server.uri) as remote:
        failing = observation(0)
        failing = Observation(failing.agentview_rgb, failing.wrist_rgb, failing.state, "fail")
        with pytest.raises(PolicyRejectedError, match="inference failed: RuntimeError: boom"):
            remote.infer(failing)
        np.testing.assert_array_equal(
            remote.infer(observation(0)).actions, local(policy, observation(0))[0]
        )


def test_the_server_refuses_metadata_that_overrides_its_own(policy):
    with pytest.raises(ValueError, match="chunk_length"):
        PolicyServer(policy, metadata={"chunk_length": 9})


# ------------------------------------------------------------------ (d) a dead server


def test_a_server_that_goes_away_mid_episode_raises_policy_server_error(policy):
    server = PolicyServer(policy).start()
    remote = RemotePolicy(server.uri, timeout_s=2, connect_timeout_s=2)
    remote.infer(observation(0))
    server.stop()
    start = time.monotonic()
    with pytest.raises(PolicyServerError, match="closed the connection|cannot connect"):
        remote.infer(observation(1))
    with pytest.raises(PolicyServerError, match="cannot connect"):  # the next episode: fast
        remote.infer(observation(1))
    assert time.monotonic() - start < 2
    remote.close()


def test_a_server_that_hangs_raises_within_the_timeout_then_recovers(policy):
    recording = Recording(policy)
    with serving(recording) as server:
        remote = RemotePolicy(server.uri, timeout_s=0.5)
        recording.gate.clear()  # inference now blocks
        start = time.monotonic()
        with pytest.raises(PolicyServerError, match=r"no reply from .* within 0.5 s"):
            remote.infer(observation(0))
        assert time.monotonic() - start < 2.5
        recording.gate.set()
        chunk = remote.infer(observation(1))  # reconnected; not the stale reply
        np.testing.assert_array_equal(chunk.actions, local(policy, observation(1))[0])
        remote.close()


def test_no_server_raises_policy_server_error():
    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(PolicyServerError, match="cannot connect"):
        RemotePolicy(f"127.0.0.1:{port}", connect_timeout_s=1)


@pytest.mark.slow
def test_the_cli_serves_a_checkpoint_and_a_killed_server_errors_the_episode(policy, tmp_path):
    """python -m knows_drake.policies.server in a subprocess, killed (SIGKILL) mid-episode."""
    from knows_drake.policies.house_vla import save_checkpoint

    checkpoint = save_checkpoint(policy.model, tmp_path / "house")
    process = subprocess.Popen(
        [sys.executable, "-m", "knows_drake.policies.server", "--policy", str(checkpoint),
         "--port", "0", "--attention-layer", str(LAYER), "--attention-head", str(HEAD)],
        stdout=subprocess.PIPE, text=True, env=os.environ | {"OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    try:
        line = process.stdout.readline()
        assert line.startswith("serving on ws://127.0.0.1:"), line
        remote = RemotePolicy(line.split()[-1], timeout_s=5)
        chunk = remote.infer(observation(0))
        actions, grid = local(policy, observation(0))
        np.testing.assert_array_equal(chunk.actions, actions)
        np.testing.assert_allclose(chunk.attention_grid, grid, rtol=0, atol=1e-12)
        process.kill()
        process.wait(5)
        start = time.monotonic()
        with pytest.raises(PolicyServerError):
            remote.infer(observation(1))
        assert time.monotonic() - start < 5
        remote.close()
    finally:
        process.kill()
        process.wait(5)


def test_the_cli_refuses_attention_kernels_and_a_cpu_cuda_graph_for_the_house_vla(capsys):
    with pytest.raises(SystemExit) as stopped:
        server_main(["--policy", "house", "--attention-kernels", "eager", "--port", "0"])
    assert stopped.value.code == 2
    assert "--attention-kernels applies to pi0.5 only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stopped:
        server_main(["--policy", "house", "--compile", "cudagraphs", "--port", "0"])
    assert stopped.value.code == 2
    assert "--compile cudagraphs: compile mode 'cudagraphs' captures a CUDA graph" in (
        capsys.readouterr().err
    )
