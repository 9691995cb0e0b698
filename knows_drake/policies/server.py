"""A policy over a websocket, in openpi's protocol: the server, a client backend, the codec.

The protocol is openpi's (`openpi_client.websocket_client_policy` and openpi's
`serving/websocket_policy_server.py`), so that either side can be swapped for openpi's own:

1. On connect the server sends one binary frame: a msgpack dict of metadata.
2. Each request is a binary frame, a msgpack dict: an observation (keys below).
3. Each reply is a binary frame, a msgpack dict with "actions", or, when the request failed, a
   *text* frame holding the reason (openpi's client raises RuntimeError on a text frame).
   openpi's server closes the connection after an error; this one keeps serving.

Arrays travel as in `openpi_client.msgpack_numpy` (msgpack + numpy, never pickle): an ndarray is
the map {b"__ndarray__": True, b"data": raw bytes (C order), b"dtype": dtype.str,
b"shape": shape}, a numpy scalar {b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}.
Object, void (structured) and complex dtypes are refused both ways, as openpi refuses them when
packing; this codec also refuses them, and anything malformed, when unpacking.

Observation keys (openpi's LIBERO example, `examples/libero/main.py`; our Observation fields):

    "observation/image"        (H, W, 3) uint8  <- Observation.agentview_rgb
    "observation/wrist_image"  (H, W, 3) uint8  <- Observation.wrist_rgb
    "observation/state"        (8,) float       <- Observation.state (eef position 3,
                                                   axis-angle 3, gripper fingers 2)
    "prompt"                   str              <- Observation.instruction

Images are upright (openpi's LIBERO example rotates robosuite's renders by 180 degrees before
sending; our Observation images are upright already) and are not resized here: the server
refuses a size the policy does not take (metadata "image_size"). Other keys are ignored.

Reply: {"actions": (H, 7) float64, "attention_grid": (rows, cols) float64 (only when the server
has an attention reader), "server_timing": {"infer_ms": float}}.

Reset, an extension: the request {"control": "reset"} calls the policy's reset() and is answered
{"reset": True}. openpi's client never sends it (its reset() is local and empty) and openpi's
server does not know it, so RemotePolicy sends it only to servers whose metadata says
"supports_reset".

The client backend, RemotePolicy, is a Policy: its chunks are RemoteActionChunk, an ActionChunk
with the server's attention grid in `attention_grid` (no layer inputs, no layout: extraction
happens on the server, where the model is), also kept as RemotePolicy.last_attention_grid.
Any failure of the transport (no server, a timeout, the connection lost, a malformed reply)
raises PolicyServerError with the reason; a request the server refused raises its subclass
PolicyRejectedError. Raised inside an episode, either ends that episode as errored.

Serving: python -m knows_drake.policies.server --policy house|<checkpoint> --port 8000
[--host 0.0.0.0]. Bound to 127.0.0.1 unless --host says otherwise.

openpi's client for the interop test: `openpi-client` 0.1.2 pins numpy < 2 (this project needs
numpy 2), so it is installed without its dependencies; what its websocket client imports
(msgpack, websockets, typing_extensions) is here anyway:
    pip install msgpack websockets dm-tree && pip install --no-deps openpi-client==0.1.2
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import http
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from knows_drake.policies.interface import ACTION_SIZE, STATE_SIZE, ActionChunk, Observation
from knows_drake.policies.loading import PI05_ATTENTION_KERNELS

logger = logging.getLogger(__name__)

# ------------------------------------------------------------------ the msgpack + numpy codec

# Kinds that travel: bool, signed/unsigned int, float, datetime/timedelta, bytes, str. Refused:
# object ("O": would need pickle), void/structured ("V") and complex ("c"), as openpi refuses
# them, and numpy 2's variable-width StringDType ("T"), which has no fixed-size buffer.
ARRAY_KINDS = frozenset("biufmMSU")


class CodecError(ValueError):
    """A value that cannot be encoded, or bytes that are not a valid message."""


def _checked_dtype(dtype) -> np.dtype:
    if isinstance(dtype, np.dtype):
        checked = dtype
    else:
        if not isinstance(dtype, str):
            raise CodecError(f"an array's dtype must be a string, got {type(dtype).__name__}")
        try:
            checked = np.dtype(dtype)
        except TypeError as error:
            raise CodecError(f"unknown dtype {dtype!r}: {error}") from None
    if checked.kind not in ARRAY_KINDS or checked.hasobject or checked.shape != ():
        raise CodecError(f"dtype {checked} (kind {checked.kind!r}) is not supported")
    return checked


def _encode(value):
    if isinstance(value, np.ndarray):
        dtype = _checked_dtype(value.dtype)
        return {
            b"__ndarray__": True,
            b"data": value.tobytes(),
            b"dtype": dtype.str,
            b"shape": value.shape,
        }
    if isinstance(value, np.generic):
        dtype = _checked_dtype(value.dtype)
        return {b"__npgeneric__": True, b"data": value.item(), b"dtype": dtype.str}
    raise CodecError(f"cannot encode a {type(value).__name__}")


def _decode(value: dict):
    if b"__ndarray__" in value:
        dtype = _checked_dtype(value.get(b"dtype"))
        shape, data = value.get(b"shape"), value.get(b"data")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise CodecError(f"an array's shape must be non-negative integers, got {shape!r}")
        if not isinstance(data, bytes):
            raise CodecError(f"an array's data must be bytes, got {type(data).__name__}")
        if len(data) != math.prod(shape) * dtype.itemsize:
            raise CodecError(
                f"{len(data)} bytes do not hold a {dtype} array of shape {tuple(shape)}"
            )
        # A copy: writable and independent of the message buffer.
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if b"__npgeneric__" in value:
        dtype = _checked_dtype(value.get(b"dtype"))
        try:
            return dtype.type(value.get(b"data"))
        except (TypeError, ValueError, OverflowError) as error:
            raise CodecError(f"bad {dtype} scalar: {error}") from None
    return value


def packb(value) -> bytes:
    """msgpack bytes of `value` (dicts, lists, str, bytes, numbers, numpy arrays and scalars);
    CodecError for anything else (never pickle)."""
    try:
        return msgpack.packb(value, default=_encode, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as error:
        raise CodecError(f"cannot encode: {error}") from None


def unpackb(data: bytes):
    """The value `packb` (or openpi_client.msgpack_numpy) encoded; CodecError if `data` is not
    a valid message."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except CodecError:
        raise
    except Exception as error:  # msgpack raises several types (ExtraData, FormatError, ...)
        raise CodecError(f"not a msgpack message ({type(error).__name__}: {error})") from None


# ------------------------------------------------------------------ the wire format

IMAGE_KEY = "observation/image"
WRIST_IMAGE_KEY = "observation/wrist_image"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
ACTIONS_KEY = "actions"
ATTENTION_KEY = "attention_grid"
CONTROL_KEY = "control"
PROTOCOL_VERSION = 1

# wire key -> Observation field
OBSERVATION_KEYS = {
    IMAGE_KEY: "agentview_rgb",
    WRIST_IMAGE_KEY: "wrist_rgb",
    STATE_KEY: "state",
    PROMPT_KEY: "instruction",
}


class BadRequestError(ValueError):
    """A request the server cannot serve (the reason is sent back)."""


def observation_to_wire(observation: Observation) -> dict:
    """Our Observation as openpi's LIBERO observation dict."""
    return {
        IMAGE_KEY: np.ascontiguousarray(observation.agentview_rgb),
        WRIST_IMAGE_KEY: np.ascontiguousarray(observation.wrist_rgb),
        STATE_KEY: np.asarray(observation.state, dtype=np.float32),
        PROMPT_KEY: observation.instruction,
    }


def _wire_image(request: Mapping, key: str, size: tuple[int, int] | None) -> np.ndarray:
    image = request[key]
    if not isinstance(image, np.ndarray):
        raise BadRequestError(
            f"{key!r} must be a uint8 (H, W, 3) array, got {type(image).__name__}"
        )
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise BadRequestError(
            f"{key!r} must be a uint8 (H, W, 3) array, got {image.dtype} {image.shape}"
        )
    if size is not None and image.shape[:2] != tuple(size):
        raise BadRequestError(f"{key!r} must be {size[0]} x {size[1]} px, got {image.shape[:2]}")
    return image


def observation_from_wire(request, image_size: tuple[int, int] | None = None) -> Observation:
    """The Observation in an openpi LIBERO observation dict, validated (BadRequestError)."""
    if not isinstance(request, Mapping):
        raise BadRequestError(f"a request must be a msgpack map, got {type(request).__name__}")
    missing = [key for key in OBSERVATION_KEYS if key not in request]
    if missing:
        raise BadRequestError(
            f"missing key(s) {missing}; an observation needs {list(OBSERVATION_KEYS)}"
        )
    agentview = _wire_image(request, IMAGE_KEY, image_size)
    wrist = _wire_image(request, WRIST_IMAGE_KEY, image_size)
    state = request[STATE_KEY]
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f":
        kind = state.dtype if isinstance(state, np.ndarray) else type(state).__name__
        raise BadRequestError(
            f"{STATE_KEY!r} must be a float array of shape ({STATE_SIZE},), got {kind}"
        )
    if state.shape != (STATE_SIZE,):
        raise BadRequestError(f"{STATE_KEY!r} must have shape ({STATE_SIZE},), got {state.shape}")
    if not np.all(np.isfinite(state)):
        raise BadRequestError(f"{STATE_KEY!r} must be finite, got {state.tolist()}")
    prompt = request[PROMPT_KEY]
    if not isinstance(prompt, str):
        raise BadRequestError(f"{PROMPT_KEY!r} must be a string, got {type(prompt).__name__}")
    try:
        return Observation(agentview, wrist, state, prompt)
    except ValueError as error:
        raise BadRequestError(str(error)) from None


# ------------------------------------------------------------------ the server


def _image_size(policy) -> tuple[int, int] | None:
    """The (H, W) a house-VLA-like policy takes (policy.model.config.image_size), else None."""
    size = getattr(getattr(getattr(policy, "model", None), "config", None), "image_size", None)
    return (int(size), int(size)) if isinstance(size, int) else None


def _health_check(connection, request):
    if request.path == "/healthz":  # as openpi's server
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


class PolicyServer:
    """Serves `policy` (a Policy) over a websocket in openpi's protocol (see the module doc).

    `attention(chunk, instruction) -> (rows, cols) grid`, when given, runs after each inference
    and its grid rides along in the reply. `metadata` is merged into the metadata sent on
    connect (it may not override this server's own keys). The socket is bound on construction
    (port 0: a free port; see `port` / `uri`); `start()` serves in a background thread,
    `serve_forever()` in this one; `stop()` closes the server and its connections. Requests are
    served one at a time (the policy is not assumed thread-safe); a malformed request or a
    failing policy gets a text-frame reason and the connection goes on.
    """

    def __init__(
        self,
        policy,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        metadata: Mapping[str, Any] | None = None,
        attention: Callable[[ActionChunk, str], np.ndarray] | None = None,
        image_size: tuple[int, int] | None = None,
        max_message_bytes: int = 64 * 2**20,
    ):
        from websockets.sync.server import serve

        self.policy = policy
        self.attention = attention
        self.image_size = tuple(image_size) if image_size is not None else _image_size(policy)
        self.metadata = {
            "server": "knows_drake",
            "protocol": PROTOCOL_VERSION,
            "chunk_length": int(policy.chunk_length),
            "action_size": ACTION_SIZE,
            "state_size": STATE_SIZE,
            "image_size": list(self.image_size) if self.image_size else None,
            "observation_keys": dict(OBSERVATION_KEYS),
            "attention_grid": attention is not None,
            "supports_reset": True,
        }
        clashes = sorted(set(metadata or {}) & set(self.metadata))
        if clashes:
            raise ValueError(f"metadata may not override the server's own keys {clashes}")
        self.metadata.update(metadata or {})
        self._metadata_frame = packb(self.metadata)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stopped = False
        self._connections: set = set()
        self._connections_lock = threading.Lock()
        self._server = serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=max_message_bytes,
            process_request=_health_check,
        )
        self.host, self.port = self._server.socket.getsockname()[:2]

    @property
    def uri(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def serve_forever(self) -> None:
        logger.info("serving %s on %s", type(self.policy).__name__, self.uri)
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Serves in a daemon thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self.serve_forever, name=f"policy-server-{self.port}", daemon=True
            )
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stops accepting, closes open connections (code 1001) and waits for their handlers
        (a handler inside a slow inference finishes it first). Idempotent."""
        with self._connections_lock:
            first, self._stopped = not self._stopped, True
            open_connections = list(self._connections)
        if first:
            # Closed here too, not only by shutdown(): older websockets leave them open.
            for connection in open_connections:
                with contextlib.suppress(Exception):
                    connection.close(1001, "policy server stopping")
            self._server.shutdown()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *_):
        self.stop()

    # one connection (a thread of the websockets server)
    def _handle(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = connection.remote_address
        with self._connections_lock:
            if self._stopped:
                connection.close(1001, "policy server stopping")
                return
            self._connections.add(connection)
        logger.info("connection from %s", peer)
        try:
            connection.send(self._metadata_frame)
            while True:
                message = connection.recv()
                connection.send(self.reply(message))
        except ConnectionClosed:
            logger.info("connection from %s closed", peer)
        finally:
            with self._connections_lock:
                self._connections.discard(connection)

    def reply(self, message: bytes | str) -> bytes | str:
        """The reply frame to one request frame: msgpack bytes, or a str reason on failure."""
        try:
            if isinstance(message, str):
                raise BadRequestError("expected a binary (msgpack) frame, got a text frame")
            try:
                request = unpackb(message)
            except CodecError as error:
                raise BadRequestError(str(error)) from None
            if isinstance(request, Mapping) and CONTROL_KEY in request:
                command = request[CONTROL_KEY]
                if command != "reset":
                    raise BadRequestError(f"unknown control {command!r}; known: 'reset'")
                return self._reset()
            observation = observation_from_wire(request, self.image_size)
        except BadRequestError as error:
            logger.warning("bad request: %s", error)
            return f"bad request: {error}"
        try:
            return self._infer(observation)
        except Exception as error:  # noqa: BLE001 - the server must keep serving
            logger.exception("inference failed")
            return f"inference failed: {type(error).__name__}: {error}"

    def _reset(self) -> bytes | str:
        try:
            with self._lock:
                self.policy.reset()
        except Exception as error:  # noqa: BLE001 - the server must keep serving
            logger.exception("reset failed")
            return f"reset failed: {type(error).__name__}: {error}"
        return packb({"reset": True})

    def _infer(self, observation: Observation) -> bytes:
        with self._lock:
            start = time.perf_counter()
            chunk = self.policy.infer(observation)
            infer_ms = (time.perf_counter() - start) * 1e3
            reply = {ACTIONS_KEY: np.asarray(chunk.actions, dtype=np.float64)}
            if self.attention is not None:
                grid = np.asarray(self.attention(chunk, observation.instruction), np.float64)
                if grid.ndim != 2:
                    raise ValueError(f"the attention reader returned shape {grid.shape}")
                reply[ATTENTION_KEY] = grid
        expected = (self.metadata["chunk_length"], ACTION_SIZE)
        if reply[ACTIONS_KEY].shape != expected:
            raise ValueError(f"the policy returned {reply[ACTIONS_KEY].shape}, not {expected}")
        reply["server_timing"] = {"infer_ms": infer_ms}
        return packb(reply)


# ------------------------------------------------------------------ the client backend


class PolicyServerError(RuntimeError):
    """The policy server could not be reached, timed out, went away or answered nonsense."""


class PolicyRejectedError(PolicyServerError):
    """The server answered a request with a reason instead of actions (the connection lives)."""


@dataclass(frozen=True, eq=False)
class RemoteActionChunk(ActionChunk):
    """An ActionChunk from a server: `attention_grid` is the server's (rows, cols) grid for this
    chunk, None when the server reads none. layer_inputs and layout stay empty (the hooked
    inputs never leave the server)."""

    attention_grid: np.ndarray | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.attention_grid is not None:
            grid = np.array(self.attention_grid, dtype=np.float64)
            grid.flags.writeable = False
            object.__setattr__(self, "attention_grid", grid)


def read_remote_grid(chunk: ActionChunk) -> np.ndarray:
    """`chunk -> grid` for a RemotePolicy's chunks (e.g. MakeKnowsDiagram's read_grid)."""
    grid = getattr(chunk, "attention_grid", None)
    if grid is None:
        raise ValueError("the chunk carries no attention grid: the server reads no attention")
    return grid


class RemotePolicy:
    """A Policy whose inference runs on a policy server in openpi's protocol (ours or openpi's).

    Connects on construction, to read the metadata: `chunk_length` comes from it, or, for a
    server that does not send one (openpi's), from the `chunk_length` argument. Each request
    waits at most `timeout_s` for its reply (connecting: `connect_timeout_s`). A transport
    failure raises PolicyServerError and drops the connection; the next call reconnects, so a
    sweep of episodes goes on once the server is back.
    """

    def __init__(
        self,
        uri: str,
        *,
        timeout_s: float = 30.0,
        connect_timeout_s: float = 10.0,
        chunk_length: int | None = None,
    ):
        self.uri = uri if uri.startswith(("ws://", "wss://")) else f"ws://{uri}"
        self.timeout_s, self.connect_timeout_s = float(timeout_s), float(connect_timeout_s)
        self._connection = self._stack = None
        self.last_attention_grid: np.ndarray | None = None
        self.metadata = self._connect()
        declared = self.metadata.get("chunk_length", chunk_length)
        if declared is None:
            self.close()
            raise PolicyServerError(
                f"{self.uri} sends no chunk_length in its metadata; pass chunk_length="
            )
        self.chunk_length = int(declared)

    def _connect(self) -> dict:
        from websockets.sync.client import connect

        stack = contextlib.ExitStack()
        try:  # entered as a context manager: websockets >= 17 deprecates bare connect()
            connection = stack.enter_context(
                connect(
                    self.uri,
                    compression=None,
                    max_size=None,
                    open_timeout=self.connect_timeout_s,
                    close_timeout=1.0,
                )
            )
        except Exception as error:  # noqa: BLE001 - refused, unresolvable, handshake failed
            raise PolicyServerError(
                f"cannot connect to {self.uri}: {type(error).__name__}: {error}"
            ) from error
        self._connection, self._stack = connection, stack
        metadata = self._receive(self.connect_timeout_s, "metadata")
        if not isinstance(metadata, dict):
            self.close()
            raise PolicyServerError(f"{self.uri} sent {type(metadata).__name__} as metadata")
        if hasattr(self, "chunk_length") and metadata.get("chunk_length", self.chunk_length) != (
            self.chunk_length
        ):
            self.close()
            raise PolicyServerError(
                f"{self.uri} now serves chunks of {metadata['chunk_length']}, "
                f"not {self.chunk_length}"
            )
        return metadata

    def _receive(self, timeout_s: float, what: str):
        from websockets.exceptions import ConnectionClosed

        try:
            frame = self._connection.recv(timeout=timeout_s)
        except TimeoutError:
            self.close()  # a late reply would be read as the next one's
            raise PolicyServerError(f"no {what} from {self.uri} within {timeout_s:g} s") from None
        except ConnectionClosed as error:
            self.close()
            raise PolicyServerError(f"{self.uri} closed the connection ({error})") from None
        if isinstance(frame, str):
            raise PolicyRejectedError(f"{self.uri} refused the request: {frame}")
        try:
            return unpackb(frame)
        except CodecError as error:
            self.close()
            raise PolicyServerError(f"{self.uri} sent an unreadable {what}: {error}") from None

    def _request(self, request: dict, what: str):
        from websockets.exceptions import ConnectionClosed

        if self._connection is None:
            self._connect()
        try:
            self._connection.send(packb(request))
        except ConnectionClosed as error:
            self.close()
            raise PolicyServerError(f"{self.uri} closed the connection ({error})") from None
        reply = self._receive(self.timeout_s, what)
        if not isinstance(reply, dict):
            raise PolicyServerError(f"{self.uri} sent {type(reply).__name__} as {what}")
        return reply

    def reset(self) -> None:
        """Forgets the last grid; resets the server's policy if the server supports it."""
        self.last_attention_grid = None
        if self.metadata.get("supports_reset"):
            self._request({CONTROL_KEY: "reset"}, "reset reply")

    def infer(self, observation: Observation) -> RemoteActionChunk:
        self.last_attention_grid = None
        reply = self._request(observation_to_wire(observation), "reply")
        actions = reply.get(ACTIONS_KEY)
        expected = (self.chunk_length, ACTION_SIZE)
        if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu":
            raise PolicyServerError(f"{self.uri} sent no numeric 'actions' array")
        if actions.shape != expected or not np.all(np.isfinite(actions)):
            raise PolicyServerError(
                f"{self.uri} sent actions {actions.shape}, expected finite {expected}"
            )
        grid = reply.get(ATTENTION_KEY)
        if grid is not None and (
            not isinstance(grid, np.ndarray)
            or grid.ndim != 2
            or grid.dtype.kind != "f"
            or not np.all(np.isfinite(grid))
        ):
            raise PolicyServerError(f"{self.uri} sent a malformed attention grid")
        chunk = RemoteActionChunk(actions=actions, attention_grid=grid)
        self.last_attention_grid = chunk.attention_grid
        return chunk

    def close(self) -> None:
        stack, self._connection, self._stack = self._stack, None, None
        if stack is not None:
            with contextlib.suppress(Exception):  # it is going away anyway
                stack.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *_):
        self.close()


# ------------------------------------------------------------------ python -m


def house_attention(policy, layer: int, head: int, camera: str = "agentview"):
    """`attention(chunk, instruction) -> grid` of a HouseVlaPolicy hooked at `layer`."""
    return functools.partial(_house_grid, policy.model, layer=layer, head=head, camera=camera)


def _house_grid(model, chunk, instruction, *, layer, head, camera):
    from knows_drake.attention.extraction import extract_grid

    return extract_grid(model, chunk, instruction, layer, head, camera=camera)


def pi05_attention(policy, layer: int, head: int, camera: str = "agentview"):
    """`attention(chunk, instruction) -> grid` of a Pi05Policy hooked at `layer` (upright)."""
    return functools.partial(_pi05_grid, policy, layer=layer, head=head, camera=camera)


def _pi05_grid(policy, chunk, instruction, *, layer, head, camera):
    from knows_drake.attention.extraction import pi05_grid

    return policy.grid_to_upright(pi05_grid(policy.model, chunk, layer, head, camera=camera))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m knows_drake.policies.server",
        description="Serve a VLA (the house VLA or pi0.5) over a websocket in openpi's protocol.",
    )
    parser.add_argument(
        "--policy",
        default="house",
        help="'house' (the shipped checkpoint), a house-VLA or pi0.5 checkpoint folder, or a "
        "hub id such as lerobot/pi05_libero_finetuned",
    )
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000, help="0: any free port")
    parser.add_argument("--device", help="default: cpu for the house VLA, cuda (if any) for pi0.5")
    parser.add_argument(
        "--attention-layer", type=int, help="default: the house checkpoint's selection"
    )
    parser.add_argument(
        "--attention-head", type=int, help="default: the house checkpoint's selection"
    )
    parser.add_argument("--no-attention", action="store_true", help="send no attention grid")
    parser.add_argument(
        "--attention-kernels", choices=PI05_ATTENTION_KERNELS, default="sdpa",
        help="pi0.5: fused SDPA attention or lerobot's eager attention",
    )  # fmt: skip
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT, HouseVlaPolicy, load_checkpoint
    from knows_drake.policies.loading import load_vla, vla_kind

    kind = vla_kind(arguments.policy)
    if kind not in ("house", "pi05"):
        parser.error(f"--policy {arguments.policy!r}: not a house-VLA or pi0.5 checkpoint")
    if arguments.attention_kernels != "sdpa" and kind != "pi05":
        parser.error("--attention-kernels applies to pi0.5 only")
    layer, head = arguments.attention_layer, arguments.attention_head
    if kind == "house":
        checkpoint = SHIPPED_CHECKPOINT if arguments.policy == "house" else arguments.policy
        try:
            model, _ = load_checkpoint(checkpoint)
        except ValueError as error:
            parser.error(str(error))
        layer = model.config.attention_layer if layer is None else layer
        head = model.config.attention_head if head is None else head
    else:
        checkpoint = arguments.policy
    reads_attention = not arguments.no_attention and layer is not None and head is not None
    if not arguments.no_attention and not reads_attention:
        logger.warning("no attention unit (selected in the checkpoint or given): actions only")
    hooked = (layer,) if reads_attention else ()
    if kind == "house":
        policy = HouseVlaPolicy(model, hooked_layers=hooked, device=arguments.device or "cpu")
        attention = house_attention(policy, layer, head) if reads_attention else None
    else:
        from knows_drake.policies.pi05 import Pi05WeightsError

        try:
            policy = load_vla(
                checkpoint,
                device=arguments.device,
                hooked_layers=hooked,
                attention=arguments.attention_kernels,
            )
        except (Pi05WeightsError, OSError, ValueError) as error:
            parser.error(f"--policy {checkpoint}: {error}")
        attention = pi05_attention(policy, layer, head) if reads_attention else None
    server = PolicyServer(
        policy,
        host=arguments.host,
        port=arguments.port,
        metadata={"checkpoint": str(checkpoint)},
        attention=attention,
    )
    print(f"serving on {server.uri}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


if __name__ == "__main__":
    main()
