"""RemotePolicy: a Policy whose inference runs on a policy server in openpi's protocol (ours,
knows_drake.policies.server, or openpi's own; the format is in knows_drake.policies.wire).

Its chunks are RemoteActionChunk, an ActionChunk with the server's attention grid in
`attention_grid` (no layer inputs, no layout: extraction happens on the server, where the model
is), also kept as RemotePolicy.last_attention_grid. Any failure of the transport (no server, a
timeout while sending or waiting, the connection lost, a malformed reply) raises
PolicyServerError with the reason; a request the server refused raises its subclass
PolicyRejectedError. Raised inside an episode, either ends that episode as errored.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from knows_drake.policies.interface import ACTION_SIZE, ActionChunk, Observation
from knows_drake.policies.wire import (
    ACTIONS_KEY,
    ATTENTION_KEY,
    CONTROL_KEY,
    CodecError,
    observation_to_wire,
    packb,
    send_within,
    short,
    unpackb,
)

# The largest frame a client takes from a server (metadata, replies of a few kB).
MAX_REPLY_BYTES = 16 * 2**20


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


def _server_grid(chunk: ActionChunk, instruction: str) -> np.ndarray:
    grid = getattr(chunk, "attention_grid", None)
    if grid is None:
        raise ValueError("the chunk carries no attention grid: the server reads no attention")
    return grid


class RemotePolicy:
    """A Policy served over a websocket in openpi's protocol.

    Connects on construction, to read the metadata: `chunk_length` comes from it, or, for a
    server that does not send one (openpi's), from the `chunk_length` argument. Each request,
    sending included, takes at most `timeout_s` (connecting: `connect_timeout_s`). A transport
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
        stack = contextlib.ExitStack()
        try:  # entered as a context manager: websockets >= 17 deprecates bare connect()
            connection = stack.enter_context(
                connect(
                    self.uri,
                    compression=None,
                    max_size=MAX_REPLY_BYTES,
                    open_timeout=self.connect_timeout_s,
                    close_timeout=1.0,
                )
            )
        except InvalidStatus as error:  # e.g. 503: the server is full; its body says why
            status, body = error.response.status_code, error.response.body or b""
            body = body.decode(errors="replace").strip()[:200]
            raise PolicyServerError(
                f"cannot connect to {self.uri}: HTTP {status} {body}"
            ) from error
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

    def _receive(self, timeout_s: float, what: str, *, timeout_named: float | None = None):
        try:
            frame = self._connection.recv(timeout=max(timeout_s, 1e-3))
        except TimeoutError:
            self.close()  # a late reply would be read as the next one's
            named = timeout_s if timeout_named is None else timeout_named
            raise PolicyServerError(f"no {what} from {self.uri} within {named:g} s") from None
        except ConnectionClosed as error:
            self.close()
            raise PolicyServerError(f"{self.uri} closed the connection ({error})") from None
        if isinstance(frame, str):
            raise PolicyRejectedError(f"{self.uri} refused the request: {short(frame, 500)}")
        try:
            return unpackb(frame)
        except CodecError as error:
            self.close()
            raise PolicyServerError(f"{self.uri} sent an unreadable {what}: {error}") from None

    def _request(self, request: dict, what: str):
        if self._connection is None:
            self._connect()
        frame = packb(request)
        limit = self.metadata.get("max_message_bytes")
        if isinstance(limit, int) and len(frame) > limit:
            raise PolicyRejectedError(
                f"the request is {len(frame)} bytes; {self.uri} takes at most {limit} "
                f"(images of {self.metadata.get('image_size') or 'a smaller size'})"
            )
        deadline = time.monotonic() + self.timeout_s
        try:
            send_within(self._connection, frame, self.timeout_s)
        except TimeoutError:
            self.close()
            raise PolicyServerError(
                f"could not send a request to {self.uri} within {self.timeout_s:g} s: the "
                "server is not reading"
            ) from None
        except (ConnectionClosed, OSError) as error:
            self.close()
            raise PolicyServerError(f"{self.uri} closed the connection ({error})") from None
        reply = self._receive(deadline - time.monotonic(), what, timeout_named=self.timeout_s)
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

    def attention_reader(
        self, layer: int | None = None, head: int | None = None, camera: str = "agentview"
    ) -> Callable[[ActionChunk, str], np.ndarray]:
        """`(chunk, instruction) -> grid`: the agent-view grid the server sent with the chunk
        (upright). `layer` and `head` are ignored: the server chose the unit when it started."""
        if camera != "agentview":
            raise ValueError(f"a policy server sends the agent-view grid only, not {camera!r}")
        if self.metadata.get("attention_grid") is False:
            raise ValueError(
                f"{self.uri} sends no attention grid (started with --no-attention or without "
                "an attention unit)"
            )
        return _server_grid

    def close(self) -> None:
        stack, self._connection, self._stack = self._stack, None, None
        if stack is not None:
            with contextlib.suppress(Exception):  # it is going away anyway
                stack.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *_):
        self.close()


__all__ = [
    "PolicyRejectedError",
    "PolicyServerError",
    "RemoteActionChunk",
    "RemotePolicy",
]
