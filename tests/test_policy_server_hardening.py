"""The policy server and client on a shared host: what a hostile or stuck peer can do to them.

Every test runs on localhost, with bounded loops and joins; a thread or process a test starts is
released or stopped by the test (sockets closed, processes killed by their id).
"""

import base64
import hashlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.interface import Observation
from knows_drake.policies.remote import PolicyServerError, RemotePolicy
from knows_drake.policies.server import PolicyServer
from knows_drake.policies.wire import (
    MAX_REASON_CHARS,
    REQUEST_LIMITS,
    CodecError,
    packb,
    request_frame_limit,
    unpackb,
)

INSTRUCTION = "pick up the black bowl and place it on the plate"
LAYER, HEAD = 1, 3
SIZE = 32


def tiny_policy(seed=0):
    torch.manual_seed(seed)
    config = HouseVlaConfig.for_image_size(
        SIZE, width=32, layers=2, heads=4, kv_heads=2, chunk=4,
        vocabulary=["<pad>", "<unk>", *INSTRUCTION.split()],
    )  # fmt: skip
    return HouseVlaPolicy(HouseVla(config), hooked_layers=(LAYER,))


@pytest.fixture(scope="module")
def policy():
    return tiny_policy()


def observation(seed=0, size=SIZE, state=None):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    state = rng.normal(size=8) if state is None else state
    return Observation(image, image.copy(), state, INSTRUCTION)


def request(obs, **changes):
    frame = {
        "observation/image": obs.agentview_rgb,
        "observation/wrist_image": obs.wrist_rgb,
        "observation/state": np.asarray(obs.state, np.float32),
        "prompt": obs.instruction,
    }
    return frame | changes


class Wrapped:
    """A policy double around the tiny house VLA: `actions` / `grid` replace what it returns."""

    def __init__(self, policy, actions=None, grid=None):
        self.policy, self.chunk_length, self.model = policy, policy.chunk_length, policy.model
        self.actions, self.grid = actions, grid
        self.gate = threading.Event()
        self.gate.set()

    def reset(self):
        self.policy.reset()

    def infer(self, obs):
        self.gate.wait(10)
        chunk = self.policy.infer(obs)
        if self.actions is not None:
            return type(chunk)(np.full_like(chunk.actions, self.actions), chunk.layer_inputs,
                               chunk.layout)  # fmt: skip
        return chunk

    def attention_reader(self, layer=None, head=None, camera="agentview"):
        read = self.policy.attention_reader(layer, head, camera)
        return read if self.grid is None else (lambda chunk, instruction: self.grid)


def exchange(server, frames):
    """The server's reply frames to `frames`, sent one at a time on one connection."""
    with connect(server.uri, max_size=None, open_timeout=5) as connection:
        unpackb(connection.recv(timeout=5))  # metadata
        replies = []
        for frame in frames:
            connection.send(frame)
            replies.append(connection.recv(timeout=10))
        return replies


def stop_within(server, seconds):
    """Calls server.stop() in a thread; whether it returned within `seconds`."""
    stopper = threading.Thread(target=server.stop, daemon=True)
    stopper.start()
    stopper.join(seconds)
    return not stopper.is_alive()


# ------------------------------------------------------------------ raw websocket peers

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def websocket_frame(payload: bytes, masked: bool) -> bytes:
    """One binary websocket frame (clients mask, servers do not)."""
    size = len(payload)
    mask_bit = 0x80 if masked else 0
    if size < 126:
        header = bytes([0x82, mask_bit | size])
    elif size < 2**16:
        header = bytes([0x82, mask_bit | 126]) + size.to_bytes(2, "big")
    else:
        header = bytes([0x82, mask_bit | 127]) + size.to_bytes(8, "big")
    if not masked:
        return header + payload
    mask = os.urandom(4)
    data = np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), size)
    return header + mask + data.tobytes()


def read_http_head(sock) -> bytes:
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        head += chunk
    return head


class StuckClient:
    """Completes the websocket handshake, then sends only what it is told and never reads (its
    receive buffer kept small, so that the server's sends block)."""

    def __init__(self, server):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.settimeout(5)
        self.sock.connect((server.host, server.port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET / HTTP/1.1\r\nHost: {server.host}:{server.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            .encode()
        )  # fmt: skip
        assert b" 101 " in read_http_head(self.sock).split(b"\r\n")[0]

    def send(self, payload: bytes):
        self.sock.sendall(websocket_frame(payload, masked=True))

    def close(self):
        self.sock.close()


class SilentServer:
    """Accepts one websocket connection, sends `metadata`, then never reads (a stopped or
    wedged server; its receive buffer kept small, so that the client's sends block)."""

    def __init__(self, metadata):
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]
        self.metadata, self.release, self.peer = metadata, threading.Event(), None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        self.listener.settimeout(10)
        peer, _ = self.listener.accept()
        self.peer = peer
        head = read_http_head(peer).decode()
        key = next(line.split(":", 1)[1].strip() for line in head.split("\r\n")
                   if line.lower().startswith("sec-websocket-key"))  # fmt: skip
        accept = base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()
        peer.sendall(
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept}\r\n\r\n".encode()
        )
        peer.sendall(websocket_frame(packb(self.metadata), masked=False))
        self.release.wait(30)

    def close(self):
        self.release.set()
        self.thread.join(5)
        for sock in (self.peer, self.listener):
            if sock is not None:
                sock.close()


# ------------------------------------------------------------------ 1. a control not a string


@pytest.mark.parametrize(
    "control", [np.array(["reset", "reset"]), np.zeros(3), 7, None, ["reset"], b"reset"]
)
def test_a_control_that_is_not_a_string_gets_a_reason_and_the_connection_goes_on(policy, control):
    with PolicyServer(policy) as server:
        refused, served = exchange(
            server, [packb({"control": control}), packb(request(observation()))]
        )
    assert isinstance(refused, str) and refused.startswith("bad request: unknown control")
    assert unpackb(served)["actions"].shape == (4, 7)


# ------------------------------------------------------------------ 2. what goes out is checked


@pytest.mark.parametrize("index, value", [(3, 2e19), (0, 3e38), (7, -1e5)])
def test_an_extreme_finite_state_is_refused_not_answered_with_nan(policy, index, value):
    state = np.zeros(8, np.float32)
    state[index] = value
    frame = packb(request(observation(), **{"observation/state": state}))
    with PolicyServer(policy, attention_unit=(LAYER, HEAD)) as server:
        (reply,) = exchange(server, [frame])
    assert isinstance(reply, str) and "must lie within" in reply, reply


@pytest.mark.parametrize(
    "actions, grid, reason",
    [(np.nan, None, "non-finite actions"), (np.inf, None, "non-finite actions"),
     (None, np.full((16, 16), np.nan), "attention grid is not finite")],
)  # fmt: skip
def test_non_finite_actions_or_grids_are_never_sent(policy, actions, grid, reason):
    double = Wrapped(policy, actions=actions, grid=grid)
    with PolicyServer(double, attention_unit=(LAYER, HEAD)) as server:
        (reply,) = exchange(server, [packb(request(observation()))])
    assert isinstance(reply, str) and reply.startswith("inference failed") and reason in reply


# ------------------------------------------------------------------ 3. the client's send timeout


def test_the_client_timeout_covers_sending_to_a_server_that_does_not_read():
    silent = SilentServer({"chunk_length": 4, "supports_reset": False})
    try:
        remote = RemotePolicy(f"127.0.0.1:{silent.port}", timeout_s=1, connect_timeout_s=5)
        big = observation(size=2048)  # a 25 MB frame: far beyond the socket buffers
        outcome = []

        def call():
            try:
                remote.infer(big)
            except PolicyServerError as error:
                outcome.append(error)

        caller = threading.Thread(target=call, daemon=True)
        start = time.monotonic()
        caller.start()
        caller.join(8)
        assert not caller.is_alive(), "infer() still blocked sending after 8 s (timeout_s=1)"
        assert time.monotonic() - start < 4
        assert (
            outcome
            and "could not send a request" in str(outcome[0])
            and "within 1 s" in str(outcome[0])
        )
    finally:
        silent.close()  # releases a caller still blocked (its peer goes away)
        caller.join(5)
        remote.close()


# ------------------------------------------------------------------ 4. limits before the work


def test_frames_holding_too_much_are_refused_from_their_headers(policy):
    many_maps = msgpack.packb([[{}] * 1000] * 50)  # 50 kB; decoded: ~4 MB of dicts
    deep = b"\x91" * 5000 + b"\xc0"  # 5000 nested one-element lists
    long_prompt = packb(request(observation(), prompt="pick " * 2000))
    long_control = packb({"control": "x" * 50_000})
    wide_map = b"\xdf\xff\xff\xff\xff"  # a map header claiming 4 billion pairs
    with PolicyServer(policy) as server:
        replies = exchange(server, [many_maps, deep, long_prompt, long_control, wide_map])
    limit = REQUEST_LIMITS
    expected = [
        f"more than {limit.max_values} values",
        f"nested deeper than {limit.max_depth} levels",
        f"a string of 10000 bytes (the limit is {limit.max_string_bytes})",
        f"a string of 50000 bytes (the limit is {limit.max_string_bytes})",
        "a container of 8589934590 values",
    ]
    for reply, reason in zip(replies, expected, strict=True):
        assert isinstance(reply, str) and reply.startswith("bad request: ") and reason in reply, (
            reason,
            reply,
        )


def test_the_frame_limit_suits_the_policy_observation(policy):
    limit = request_frame_limit((SIZE, SIZE))
    assert limit == 2 * SIZE * SIZE * 3 + 64 * 2**10
    with PolicyServer(policy) as server, connect(server.uri, max_size=None) as connection:
        metadata = unpackb(connection.recv(timeout=5))
        assert metadata["max_message_bytes"] == limit
        connection.send(packb(request(observation())))  # a real observation fits
        assert isinstance(connection.recv(timeout=5), bytes)
        connection.send(b"\x00" * (limit + 1))
        with pytest.raises(ConnectionClosed) as closed:
            connection.recv(timeout=5)
    assert closed.value.rcvd.code == 1009  # message too big
    with (
        PolicyServer(policy) as server,
        RemotePolicy(server.uri) as remote,
        pytest.raises(PolicyServerError, match=f"takes at most {limit}"),
    ):
        remote.infer(observation(size=128))  # refused before sending


def test_connections_beyond_the_cap_are_refused_with_a_reason(policy):
    with PolicyServer(policy, max_connections=2) as server:
        first, second = RemotePolicy(server.uri), RemotePolicy(server.uri)
        with pytest.raises(PolicyServerError, match="HTTP 503 .*at most 2 connections"):
            RemotePolicy(server.uri, connect_timeout_s=5)
        first.close()
        third = None
        for _ in range(50):  # the server sees the close within a few ms
            try:
                third = RemotePolicy(server.uri, connect_timeout_s=5)
                break
            except PolicyServerError:
                time.sleep(0.05)
        assert third is not None and third.infer(observation()).actions.shape == (4, 7)
        second.close()
        third.close()


def test_decoding_waits_for_the_request_in_progress(policy):
    """One request at a time, decoding included: concurrent clients' frames do not add up."""
    double = Wrapped(policy)
    with (
        PolicyServer(double) as server,
        connect(server.uri) as busy,
        connect(server.uri) as other,
    ):
        unpackb(busy.recv(timeout=5))
        unpackb(other.recv(timeout=5))
        double.gate.clear()  # inference now blocks
        busy.send(packb(request(observation())))
        time.sleep(0.2)
        other.send(b"\xc1")
        with pytest.raises(TimeoutError):
            other.recv(timeout=0.5)
        double.gate.set()
        assert isinstance(busy.recv(timeout=5), bytes)
        assert "not a msgpack message" in other.recv(timeout=5)


# ------------------------------------------------------------------ 5. stuck clients, short errors


def test_error_replies_never_echo_the_request(policy):
    long_but_allowed = packb({"control": "y" * 4000})
    bad_dtype = msgpack.packb(
        {
            "observation/image": {
                b"__ndarray__": True,
                b"data": b"",
                b"dtype": "z" * 4000,
                b"shape": [0],
            }
        }  # fmt: skip
    )
    with PolicyServer(policy) as server:
        replies = exchange(server, [long_but_allowed, bad_dtype])
    for reply in replies:
        assert isinstance(reply, str) and len(reply) <= MAX_REASON_CHARS, len(reply)
    assert "unknown control 'yyy" in replies[0] and "(4002 characters)" in replies[0]


def test_stop_returns_while_a_client_holds_unread_large_replies(policy):
    big = Wrapped(policy, grid=np.ones((1500, 1500)))  # 18 MB replies
    server = PolicyServer(big, attention_unit=(LAYER, HEAD)).start()
    stuck = StuckClient(server)
    try:
        for _ in range(2):
            stuck.send(packb(request(observation())))
        time.sleep(1.0)  # the handler is now blocked sending the first reply
        start = time.monotonic()
        assert stop_within(server, 8), "stop() still blocked after 8 s"
        assert time.monotonic() - start < 6
    finally:
        stuck.close()
        server.stop()


def test_a_client_that_stops_reading_is_dropped_after_the_send_timeout(policy):
    big = Wrapped(policy, grid=np.ones((1500, 1500)))
    with PolicyServer(
        big, attention_unit=(LAYER, HEAD), max_connections=1, send_timeout_s=1.0
    ) as server:
        stuck = StuckClient(server)
        try:
            stuck.send(packb(request(observation())))
            time.sleep(0.5)
            with pytest.raises(PolicyServerError, match="503"):
                RemotePolicy(server.uri)  # the stuck client holds the only slot
            remote = None
            for _ in range(40):  # dropped after send_timeout_s
                try:
                    remote = RemotePolicy(server.uri, timeout_s=10)
                    break
                except PolicyServerError:
                    time.sleep(0.1)
            assert remote is not None, "the stuck client was never dropped"
            remote.close()
        finally:
            stuck.close()


def test_stop_returns_with_a_client_idle_mid_frame_or_mid_handshake(policy):
    server = PolicyServer(policy).start()
    idle = StuckClient(server)
    mid_frame = StuckClient(server)
    mid_frame.sock.sendall(websocket_frame(packb(request(observation())), masked=True)[:100])
    handshaking = socket.create_connection((server.host, server.port), timeout=5)
    try:
        time.sleep(0.3)
        start = time.monotonic()
        assert stop_within(server, 8)
        assert time.monotonic() - start < 6
    finally:
        for peer in (idle, mid_frame):
            peer.close()
        handshaking.close()


# ------------------------------------------------------------------ 6. stopping before serving


def test_stop_right_after_construction_or_start_returns(policy):
    assert stop_within(PolicyServer(policy), 5), "stop() before serving hung"
    assert stop_within(PolicyServer(policy).start(), 5), "stop() right after start() hung"


@pytest.mark.slow
def test_sigint_right_after_serving_on_stops_the_cli(policy, tmp_path):
    """python -m knows_drake.policies.server, interrupted as soon as it says it serves."""
    from knows_drake.policies.house_vla import save_checkpoint

    checkpoint = save_checkpoint(policy.model, tmp_path / "house")
    for _ in range(2):
        process = subprocess.Popen(
            [sys.executable, "-m", "knows_drake.policies.server", "--policy", str(checkpoint),
             "--port", "0", "--attention-layer", str(LAYER), "--attention-head", str(HEAD)],
            stdout=subprocess.PIPE, text=True, env=os.environ | {"OMP_NUM_THREADS": "1"},
        )  # fmt: skip
        try:
            assert process.stdout.readline().startswith("serving on ws://127.0.0.1:")
            process.send_signal(signal.SIGINT)
            start = time.monotonic()
            process.wait(10)
            assert time.monotonic() - start < 5
        finally:
            if process.poll() is None:
                process.kill()
                process.wait(5)


# ------------------------------------------------------------------ the decoder's extras


def test_an_array_marker_that_is_not_true_is_a_plain_map():
    frame = msgpack.packb({b"__ndarray__": False, b"data": b"\0" * 8, b"dtype": "<f8",
                           b"shape": [1]})  # fmt: skip
    decoded = unpackb(frame)
    assert isinstance(decoded, dict) and decoded[b"__ndarray__"] is False
    with pytest.raises(CodecError, match="extension types"):
        unpackb(msgpack.packb(msgpack.ExtType(5, b"x")))


# ------------------------------------------------------------------ fuzz: the reply path

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.binary(max_size=24)
)
keys = st.sampled_from(["observation/image", "observation/wrist_image", "observation/state",
                        "prompt", "control", "__ndarray__"]) | st.text(max_size=6)  # fmt: skip
array_maps = st.fixed_dictionaries(
    {
        b"__ndarray__": st.sampled_from([True, False, 1, None]),
        b"dtype": st.sampled_from(
            ["|u1", "<f4", "<f8", "|O", "<c8", "|V8", "<U2", "<M8[s]", "(2,)<f8", "bogus"]
        )
        | st.text(max_size=5),  # fmt: skip
        b"shape": st.lists(st.integers(-2, 2**40), max_size=4),
        b"data": st.binary(max_size=96),
    }
)
values = st.recursive(
    scalars | array_maps,
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(keys | st.binary(max_size=6), children, max_size=5)
    ),
    max_leaves=30,
)


@st.composite
def near_observations(draw):
    """Valid observations with any state, and up to two fields replaced by anything."""
    obs = observation(draw(st.integers(0, 3)))
    frame = request(obs)
    frame["observation/state"] = np.array(
        draw(st.lists(st.floats(-3, 3, width=32) | st.floats(width=32), min_size=8, max_size=8)),
        np.float32,
    )
    for key in draw(st.lists(st.sampled_from(sorted(frame) + ["control"]), max_size=2)):
        frame[key] = draw(values | st.just(np.zeros((SIZE, SIZE, 3), np.float32)))
    return packb(frame)


frames = (
    st.just(packb({"control": "reset"}))
    | values.map(lambda value: msgpack.packb(value, use_bin_type=True))
    | near_observations()
    | st.binary(max_size=200)
    | st.text(max_size=50)
)


def numbers_are_finite(value) -> bool:
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "fc" or bool(np.isfinite(value).all())
    if isinstance(value, float | np.floating):
        return bool(np.isfinite(value))
    if isinstance(value, dict):
        return all(numbers_are_finite(item) for item in value.values())
    if isinstance(value, list):
        return all(numbers_are_finite(item) for item in value)
    return True


@pytest.fixture(scope="module")
def fuzzed_server(policy):
    server = PolicyServer(policy, attention_unit=(LAYER, HEAD)).start()  # reply() is called
    yield server
    server.stop()


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames)
def test_fuzz_the_reply_path_never_raises_and_never_sends_non_finite(fuzzed_server, frame):
    reply = fuzzed_server.reply(frame)
    assert isinstance(reply, str | bytes)
    if isinstance(reply, str):
        assert len(reply) <= MAX_REASON_CHARS
    else:
        decoded = unpackb(reply)
        assert numbers_are_finite(decoded)
        assert "actions" in decoded or decoded == {"reset": True}
