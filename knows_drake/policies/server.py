"""A policy served over a websocket in openpi's protocol (knows_drake.policies.wire), and its
command line.

    python -m knows_drake.policies.server --policy house|<checkpoint> --port 8000 [--host 0.0.0.0]

Bound to 127.0.0.1 unless --host says otherwise. A server on a shared host meets whatever the
network sends, so each request is bounded before any work: the frame size (two images of the
size the policy takes), what the frame may hold (REQUEST_LIMITS, read from its headers before
decoding), and the number of connections; requests are served one at a time, decoding
included, so concurrent clients do not add up; replies are checked finite before they are
sent; error replies are short; a client that stops reading is cut off after `send_timeout_s`;
`stop()` returns within a few seconds whatever the clients do.

openpi's client for the interop test: `openpi-client` 0.1.2 pins numpy < 2 (this project needs
numpy 2), so it is installed without its dependencies; what its websocket client imports
(msgpack, websockets, typing_extensions) is here anyway:
    pip install msgpack websockets dm-tree && pip install --no-deps openpi-client==0.1.2
"""

from __future__ import annotations

import argparse
import contextlib
import http
import logging
import threading
import time
import weakref
from collections.abc import Mapping
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from knows_drake.policies.interface import ACTION_SIZE, STATE_SIZE, Observation
from knows_drake.policies.loading import load_vla, vla_kind
from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS, PI05_COMPILE_MODES
from knows_drake.policies.wire import (
    ACTIONS_KEY,
    ATTENTION_KEY,
    CONTROL_KEY,
    OBSERVATION_KEYS,
    PROTOCOL_VERSION,
    REQUEST_LIMITS,
    BadRequestError,
    CodecError,
    observation_from_wire,
    packb,
    reason,
    request_frame_limit,
    send_within,
    short,
    shut_down_socket,
    unpackb,
)

logger = logging.getLogger(__name__)

# A connection refused for capacity is told so with this close code ("try again later").
TRY_AGAIN_LATER = 1013


def _image_size(policy) -> tuple[int, int] | None:
    """The (H, W) a house-VLA-like policy takes (policy.model.config.image_size), else None."""
    size = getattr(getattr(getattr(policy, "model", None), "config", None), "image_size", None)
    return (int(size), int(size)) if isinstance(size, int) else None


class PolicyServer:
    """Serves `policy` (a Policy) over a websocket in openpi's protocol (see the module doc).

    `attention_unit` (layer, head), when given, makes each reply carry the grid of
    `policy.attention_reader(layer, head)` (the house VLA takes (None, None): the unit its
    checkpoint selected). `metadata` is merged into the metadata sent on connect (it may not
    override this server's own keys). The socket is bound on construction (port 0: a free port;
    see `port` / `uri`); `start()` serves in a background thread, `serve_forever()` until
    `stop()` or Ctrl-C; `stop()` closes the server and its connections.

    Limits: request frames of at most `max_message_bytes` (default: two images of the policy's
    size, or of DEFAULT_MAX_IMAGE_SIDE px when it takes any), holding what REQUEST_LIMITS
    allows; at most `max_connections` connections (more are refused, HTTP 503 or close code
    1013); a reply not taken within `send_timeout_s` drops its connection. Requests are served
    one at a time (the policy is not assumed thread-safe); a malformed request or a failing
    policy gets a short text-frame reason and the connection goes on.
    """

    def __init__(
        self,
        policy,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        metadata: Mapping[str, Any] | None = None,
        attention_unit: tuple[int | None, int | None] | None = None,
        image_size: tuple[int, int] | None = None,
        max_message_bytes: int | None = None,
        max_connections: int = 8,
        send_timeout_s: float = 10.0,
        open_timeout_s: float = 5.0,
    ):
        self.policy = policy
        self.attention = (
            policy.attention_reader(*attention_unit) if attention_unit is not None else None
        )
        self.image_size = tuple(image_size) if image_size is not None else _image_size(policy)
        self.max_message_bytes = int(max_message_bytes or request_frame_limit(self.image_size))
        self.max_connections = int(max_connections)
        self.send_timeout_s = float(send_timeout_s)
        self.metadata = {
            "server": "knows_drake",
            "protocol": PROTOCOL_VERSION,
            "chunk_length": int(policy.chunk_length),
            "action_size": ACTION_SIZE,
            "state_size": STATE_SIZE,
            "image_size": list(self.image_size) if self.image_size else None,
            "observation_keys": dict(OBSERVATION_KEYS),
            "attention_grid": self.attention is not None,
            "supports_reset": True,
            "max_message_bytes": self.max_message_bytes,
        }
        clashes = sorted(set(metadata or {}) & set(self.metadata))
        if clashes:
            raise ValueError(f"metadata may not override the server's own keys {clashes}")
        self.metadata.update(metadata or {})
        self._metadata_frame = packb(self.metadata)
        self._lock = threading.Lock()  # one request at a time, decoding included
        self._thread: threading.Thread | None = None
        self._closer: threading.Thread | None = None
        self._stopped = False
        self._connections: set = set()  # open, served by _handle
        self._all_connections = weakref.WeakSet()  # from accept on, the handshake included
        self._connections_lock = threading.Lock()
        self._server = serve(
            self._handle,
            host,
            port,
            compression=None,
            max_size=self.max_message_bytes,
            # Frames buffered per connection before reading pauses (websockets' default: 16).
            max_queue=1,
            open_timeout=open_timeout_s,
            close_timeout=1.0,
            process_request=self._process_request,
            create_connection=self._new_connection,
        )
        self.host, self.port = self._server.socket.getsockname()[:2]

    @property
    def uri(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def start(self) -> PolicyServer:
        """Serves in a daemon thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._server.serve_forever, name=f"policy-server-{self.port}", daemon=True
            )
            self._thread.start()
            logger.info("serving %s on %s", type(self.policy).__name__, self.uri)
        return self

    def serve_forever(self) -> None:
        """Serves until stop() (from another thread) or KeyboardInterrupt, which it raises."""
        self.start()
        while self._thread.is_alive():
            self._thread.join(0.5)  # a timed wait, so that Ctrl-C gets through

    def stop(self, grace_s: float = 1.0) -> None:
        """Stops accepting and closes open connections (code 1001), waiting at most `grace_s`
        for them to close politely; the sockets of those still open then (a client that is not
        reading, or still in its handshake) are shut down, and the wait ends after `grace_s`
        more. An inference under way runs to its end; its reply is dropped. Idempotent; safe
        right after construction."""
        with self._connections_lock:
            first, self._stopped = not self._stopped, True
        if first:
            # websockets' shutdown() waits until its accept loop has run; make sure it runs.
            self.start()
            self._closer = threading.Thread(
                target=self._server.shutdown, name=f"policy-server-{self.port}-stop", daemon=True
            )
            self._closer.start()
        if self._closer is None or self._closer is threading.current_thread():
            return
        self._closer.join(grace_s)
        if self._closer.is_alive():
            with self._connections_lock:
                stuck = list(self._all_connections)
            logger.warning("shutting down %d connection(s) that did not close", len(stuck))
            for connection in stuck:
                shut_down_socket(connection)
            self._closer.join(grace_s)
        if self._thread is not threading.current_thread():
            self._thread.join(grace_s)
        if self._closer.is_alive():
            logger.warning("the server did not close within %g s", 3 * grace_s)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *_):
        self.stop()

    # one connection (a thread of the websockets server)
    def _new_connection(self, *args, **kwargs) -> ServerConnection:
        connection = ServerConnection(*args, **kwargs)
        with self._connections_lock:
            self._all_connections.add(connection)  # so that stop() can reach a handshake
        return connection

    def _process_request(self, connection, request):
        if request.path == "/healthz":  # as openpi's server
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        with self._connections_lock:
            full = len(self._connections) >= self.max_connections
        if full:
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"the policy server serves at most {self.max_connections} connections at a "
                "time; try again later\n",
            )
        return None

    def _handle(self, connection) -> None:
        peer = connection.remote_address
        with self._connections_lock:
            refusal = (
                "policy server stopping"
                if self._stopped
                else f"at most {self.max_connections} connections at a time"
                if len(self._connections) >= self.max_connections
                else None
            )
            if refusal is None:
                self._connections.add(connection)
        if refusal is not None:
            with contextlib.suppress(Exception):
                connection.close(1001 if self._stopped else TRY_AGAIN_LATER, refusal)
            return
        logger.info("connection from %s", peer)
        try:
            send_within(connection, self._metadata_frame, self.send_timeout_s)
            while True:
                message = connection.recv()
                send_within(connection, self.reply(message), self.send_timeout_s)
        except ConnectionClosed:
            logger.info("connection from %s closed", peer)
        except TimeoutError:
            logger.warning("dropped %s: it took no reply for %g s", peer, self.send_timeout_s)
        finally:
            with self._connections_lock:
                self._connections.discard(connection)

    def reply(self, message: bytes | str) -> bytes | str:
        """The reply frame to one request frame: msgpack bytes, or a short str reason on
        failure. Never raises."""
        with self._lock:
            try:
                return self._reply(message)
            except Exception as error:  # noqa: BLE001 - the server must keep serving
                logger.exception("the reply failed")
                return reason("internal error", f"{type(error).__name__}: {short(str(error))}")

    def _reply(self, message: bytes | str) -> bytes | str:
        try:
            if isinstance(message, str):
                raise BadRequestError("expected a binary (msgpack) frame, got a text frame")
            try:
                request = unpackb(message, REQUEST_LIMITS)
            except CodecError as error:
                raise BadRequestError(str(error)) from None
            if isinstance(request, Mapping) and CONTROL_KEY in request:
                command = request[CONTROL_KEY]
                if not isinstance(command, str) or command != "reset":
                    raise BadRequestError(f"unknown control {short(command)}; known: 'reset'")
                return self._reset()
            observation = observation_from_wire(request, self.image_size)
        except BadRequestError as error:
            text = reason("bad request", error)
            logger.warning("%s", text)
            return text
        try:
            return self._infer(observation)
        except Exception as error:  # noqa: BLE001 - the server must keep serving
            logger.exception("inference failed")
            return reason("inference failed", f"{type(error).__name__}: {error}")

    def _reset(self) -> bytes | str:
        try:
            self.policy.reset()
        except Exception as error:  # noqa: BLE001 - the server must keep serving
            logger.exception("reset failed")
            return reason("reset failed", f"{type(error).__name__}: {error}")
        return packb({"reset": True})

    def _infer(self, observation: Observation) -> bytes:
        start = time.perf_counter()
        chunk = self.policy.infer(observation)
        infer_ms = (time.perf_counter() - start) * 1e3
        actions = np.asarray(chunk.actions, dtype=np.float64)
        expected = (self.metadata["chunk_length"], ACTION_SIZE)
        if actions.shape != expected:
            raise ValueError(f"the policy returned {actions.shape}, not {expected}")
        # What goes out is checked as what comes in: an extreme (finite) input can overflow
        # inside a model, and openpi clients would take NaN actions silently.
        if not np.all(np.isfinite(actions)):
            raise ValueError("the policy returned non-finite actions for this observation")
        reply = {ACTIONS_KEY: actions}
        if self.attention is not None:
            grid = np.asarray(self.attention(chunk, observation.instruction), np.float64)
            if grid.ndim != 2:
                raise ValueError(f"the attention reader returned shape {grid.shape}")
            if not np.all(np.isfinite(grid)):
                raise ValueError("the attention grid is not finite for this observation")
            reply[ATTENTION_KEY] = grid
        reply["server_timing"] = {"infer_ms": infer_ms}
        return packb(reply)


# ------------------------------------------------------------------ python -m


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
    parser.add_argument(
        "--compile", choices=PI05_COMPILE_MODES, default="none", dest="compile_mode",
        help="run each chunk compiled (torch.compile modes) or as one CUDA graph (cudagraphs, "
        "CUDA only), warmed up before serving; none: the eager path",
    )  # fmt: skip
    parser.add_argument(
        "--max-connections", type=int, default=8, help="connections served at a time"
    )
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    kind = vla_kind(arguments.policy)
    if kind not in ("house", "pi05"):
        parser.error(f"--policy {arguments.policy!r}: not a house-VLA or pi0.5 checkpoint")
    if arguments.attention_kernels != "sdpa" and kind != "pi05":
        parser.error("--attention-kernels applies to pi0.5 only")
    layer, head = arguments.attention_layer, arguments.attention_head
    if kind == "house":
        # lazy: torch, needed only once a model is served
        from knows_drake.policies.house_vla import (
            SHIPPED_CHECKPOINT,
            HouseVlaPolicy,
            load_checkpoint,
        )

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
        try:
            policy = HouseVlaPolicy(
                model,
                hooked_layers=hooked,
                device=arguments.device or "cpu",
                compile_mode=arguments.compile_mode,
            )
        except ValueError as error:  # e.g. cudagraphs without CUDA
            parser.error(f"--compile {arguments.compile_mode}: {error}")
    else:
        from knows_drake.policies.pi05 import Pi05WeightsError  # lazy: torch and lerobot

        try:
            policy = load_vla(
                checkpoint,
                device=arguments.device,
                hooked_layers=hooked,
                attention=arguments.attention_kernels,
                compile_mode=arguments.compile_mode,
            )
        except (Pi05WeightsError, OSError, ValueError) as error:
            parser.error(f"--policy {checkpoint}: {error}")
    metadata = {"checkpoint": str(checkpoint), "compile_mode": arguments.compile_mode}
    try:
        server = PolicyServer(
            policy,
            host=arguments.host,
            port=arguments.port,
            metadata=metadata,
            attention_unit=(layer, head) if reads_attention else None,
            max_connections=arguments.max_connections,
        )
    except ValueError as error:  # e.g. an attention unit the model does not have
        parser.error(str(error))
    report = getattr(policy, "compile_report", None)
    if report is not None and report["compile_mode"] != "none":  # on stderr: stdout's first
        extraction = ", ".join(f"{s:.1f} s" for s in report["extraction_warmup_s"].values())
        logger.info(  # line stays "serving on URI"
            "%s compiled (%s%s): warm-up %.1f s%s",
            kind,
            report["compile_mode"],
            f", {report['attention']} attention" if "attention" in report else "",
            report["warmup_s"],
            f", extraction {extraction}" if extraction else "",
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
