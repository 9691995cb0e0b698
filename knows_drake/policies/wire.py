"""openpi's policy wire format: the msgpack + numpy codec, the LIBERO observation and reply, and
the limits a server checks before it does any work on a frame.

The protocol is openpi's (`openpi_client.websocket_client_policy` and openpi's
`serving/websocket_policy_server.py`), so that either side can be swapped for openpi's own:

1. On connect the server sends one binary frame: a msgpack dict of metadata.
2. Each request is a binary frame, a msgpack dict: an observation (keys below).
3. Each reply is a binary frame, a msgpack dict with "actions", or, when the request failed, a
   *text* frame holding the reason (openpi's client raises RuntimeError on a text frame).
   openpi's server closes the connection after an error; ours keeps serving.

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
sending; our Observation images are upright already) and are not resized: the server refuses a
size the policy does not take (metadata "image_size"). Other keys are ignored.

Reply: {"actions": (H, 7) float64, "attention_grid": (rows, cols) float64 (only when the server
reads attention), "server_timing": {"infer_ms": float}}, every number finite.

Reset, an extension: the request {"control": "reset"} calls the policy's reset() and is answered
{"reset": True}. openpi's client never sends it and openpi's server does not know it, so a
client sends it only to servers whose metadata says "supports_reset".

Limits (`DecodeLimits`, `request_frame_limit`): a frame's msgpack headers are read first, without
building anything, and a frame nested too deep, holding too many values, a string too long or
an extension type is refused before msgpack decodes it; so one request costs the server a small
multiple of its frame size, never a multiple of its value count.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
from collections.abc import Mapping
from dataclasses import dataclass

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed

from knows_drake.policies.interface import STATE_SIZE, Observation

# ------------------------------------------------------------------ the msgpack + numpy codec

# Kinds that travel: bool, signed/unsigned int, float, datetime/timedelta, bytes, str. Refused:
# object ("O": would need pickle), void/structured ("V") and complex ("c"), as openpi refuses
# them, and numpy 2's variable-width StringDType ("T"), which has no fixed-size buffer.
ARRAY_KINDS = frozenset("biufmMSU")


class CodecError(ValueError):
    """A value that cannot be encoded, or bytes that are not a valid message."""


@dataclass(frozen=True)
class DecodeLimits:
    """What one msgpack message may hold: containers nested at most `max_depth` deep, at most
    `max_values` values in all (map keys and values, list items, scalars), strings of at most
    `max_string_bytes` (bytes payloads, i.e. array data, are bounded by the frame size)."""

    max_depth: int = 32
    max_values: int = 100_000
    max_string_bytes: int = 2**20


# A LIBERO observation is 4 keys, 3 arrays of 4 keys with a shape of at most 3, a prompt: about
# 50 values, 3 levels deep. The prompt is an instruction of a few words.
REQUEST_LIMITS = DecodeLimits(max_depth=8, max_values=1024, max_string_bytes=4096)
# What a client accepts from a server (metadata, replies): generous, but bounded.
REPLY_LIMITS = DecodeLimits()


def _checked_dtype(dtype) -> np.dtype:
    if isinstance(dtype, np.dtype):
        checked = dtype
    else:
        if not isinstance(dtype, str):
            raise CodecError(f"an array's dtype must be a string, got {type(dtype).__name__}")
        try:
            checked = np.dtype(dtype)
        except TypeError as error:
            raise CodecError(f"unknown dtype {short(dtype)}: {short(str(error))}") from None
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
    # Only the marker True makes a map an array, as openpi writes it; {"__ndarray__": False}
    # is a plain map.
    if value.get(b"__ndarray__") is True:
        dtype = _checked_dtype(value.get(b"dtype"))
        shape, data = value.get(b"shape"), value.get(b"data")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise CodecError(f"an array's shape must be non-negative integers, got {short(shape)}")
        if not isinstance(data, bytes):
            raise CodecError(f"an array's data must be bytes, got {type(data).__name__}")
        if len(data) != math.prod(shape) * dtype.itemsize:
            raise CodecError(
                f"{len(data)} bytes do not hold a {dtype} array of shape {short(tuple(shape))}"
            )
        # A copy: writable and independent of the message buffer.
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if value.get(b"__npgeneric__") is True:
        dtype = _checked_dtype(value.get(b"dtype"))
        try:
            return dtype.type(value.get(b"data"))
        except (TypeError, ValueError, OverflowError) as error:
            raise CodecError(f"bad {dtype} scalar: {short(str(error))}") from None
    return value


# msgpack first bytes -> payload bytes that follow a fixed-size header (ints, floats)
_FIXED = {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_STRING = {0xD9: 1, 0xDA: 2, 0xDB: 4}  # str8/16/32: bytes of the length field
_BINARY = {0xC4: 1, 0xC5: 2, 0xC6: 4}  # bin8/16/32
_ARRAY = {0xDC: 2, 0xDD: 4}  # array16/32
_MAP = {0xDE: 2, 0xDF: 4}  # map16/32
_EXTENSION = frozenset((0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8))


def check_structure(data: bytes, limits: DecodeLimits) -> None:
    """CodecError unless `data` is exactly one msgpack value within `limits`, read from its
    headers alone (payloads are skipped, nothing is built): at most `limits.max_values`
    steps whatever the frame holds."""
    size, position, values = len(data), 0, 0
    open_counts = [1]  # values still to read, per open container (the root first)

    def length(width: int) -> int:
        nonlocal position
        if position + width > size:
            raise CodecError("not a msgpack message (truncated)")
        value = int.from_bytes(data[position : position + width], "big")
        position += width
        return value

    while open_counts:
        if open_counts[-1] == 0:
            open_counts.pop()
            continue
        open_counts[-1] -= 1
        if position >= size:
            raise CodecError("not a msgpack message (truncated)")
        values += 1
        if values > limits.max_values:
            raise CodecError(f"the message holds more than {limits.max_values} values")
        first = data[position]
        position += 1
        count = payload = None
        if first <= 0x7F or first >= 0xE0 or first in (0xC0, 0xC2, 0xC3):
            continue  # fixint, nil, bool
        if first <= 0x8F:
            count = 2 * (first & 0x0F)  # fixmap
        elif first <= 0x9F:
            count = first & 0x0F  # fixarray
        elif first <= 0xBF:
            payload, kind = first & 0x1F, "string"  # fixstr
        elif first in _FIXED:
            payload, kind = _FIXED[first], "number"
        elif first in _STRING:
            payload, kind = length(_STRING[first]), "string"
        elif first in _BINARY:
            payload, kind = length(_BINARY[first]), "bytes"
        elif first in _ARRAY:
            count = length(_ARRAY[first])
        elif first in _MAP:
            count = 2 * length(_MAP[first])
        elif first in _EXTENSION:
            raise CodecError("msgpack extension types are not part of the protocol")
        else:
            raise CodecError(f"not a msgpack message (byte 0x{first:02x} starts no value)")
        if count is not None:
            if count > limits.max_values:
                raise CodecError(
                    f"a container of {count} values (the limit is {limits.max_values} in all)"
                )
            if len(open_counts) > limits.max_depth:
                raise CodecError(f"containers nested deeper than {limits.max_depth} levels")
            open_counts.append(count)
            continue
        if kind == "string" and payload > limits.max_string_bytes:
            raise CodecError(
                f"a string of {payload} bytes (the limit is {limits.max_string_bytes})"
            )
        if position + payload > size:
            raise CodecError(f"not a msgpack message (truncated in a {kind} of {payload} bytes)")
        position += payload
    if position != size:
        raise CodecError(f"not a msgpack message ({size - position} bytes follow it)")


def packb(value) -> bytes:
    """msgpack bytes of `value` (dicts, lists, str, bytes, numbers, numpy arrays and scalars);
    CodecError for anything else (never pickle)."""
    try:
        return msgpack.packb(value, default=_encode, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as error:
        raise CodecError(f"cannot encode: {short(str(error))}") from None


def unpackb(data: bytes, limits: DecodeLimits = REPLY_LIMITS):
    """The value `packb` (or openpi_client.msgpack_numpy) encoded; CodecError if `data` is not
    one valid message within `limits` (checked before decoding)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data) if not isinstance(data, bytes) else data
    check_structure(data, limits)
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except CodecError:
        raise
    except Exception as error:  # msgpack raises several types (ExtraData, FormatError, ...)
        raise CodecError(
            f"not a msgpack message ({type(error).__name__}: {short(str(error))})"
        ) from None


def short(value, limit: int = 60) -> str:
    """A bounded description of `value` for an error message (never echoes a large request)."""
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


# ------------------------------------------------------------------ the observation and reply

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
# No LIBERO state component (metres, radians, finger widths) comes near this; beyond it float32
# arithmetic in a model overflows.
MAX_STATE_MAGNITUDE = 1e3
# A request frame: two images at the largest size taken, plus this for state, prompt and keys.
FRAME_OVERHEAD_BYTES = 64 * 2**10
# The largest image side a server of a policy that takes any size (pi0.5 resizes) accepts.
DEFAULT_MAX_IMAGE_SIDE = 512
# Error replies (text frames) are cut to this: a reason never echoes a request back.
MAX_REASON_CHARS = 400


class BadRequestError(ValueError):
    """A request the server cannot serve (the reason is sent back)."""


def request_frame_limit(image_size: tuple[int, int] | None) -> int:
    """The largest request frame (bytes) for a policy taking `image_size` (H, W) images, or
    for one taking any size (None), images of up to DEFAULT_MAX_IMAGE_SIDE px."""
    height, width = image_size if image_size is not None else (DEFAULT_MAX_IMAGE_SIDE,) * 2
    return 2 * int(height) * int(width) * 3 + FRAME_OVERHEAD_BYTES


def reason(prefix: str, detail) -> str:
    """The text-frame reason `prefix: detail`, at most MAX_REASON_CHARS long."""
    text = f"{prefix}: {detail}"
    return text if len(text) <= MAX_REASON_CHARS else f"{text[: MAX_REASON_CHARS - 3]}..."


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
            f"{key!r} must be a uint8 (H, W, 3) array, got {image.dtype} {short(image.shape)}"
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
        raise BadRequestError(
            f"{STATE_KEY!r} must have shape ({STATE_SIZE},), got {short(state.shape)}"
        )
    if not np.all(np.isfinite(state)):
        raise BadRequestError(f"{STATE_KEY!r} must be finite, got {state.tolist()}")
    if np.any(np.abs(state) > MAX_STATE_MAGNITUDE):
        raise BadRequestError(
            f"{STATE_KEY!r} must lie within +-{MAX_STATE_MAGNITUDE:g} (metres, radians), "
            f"got {state.tolist()}"
        )
    prompt = request[PROMPT_KEY]
    if not isinstance(prompt, str):
        raise BadRequestError(f"{PROMPT_KEY!r} must be a string, got {type(prompt).__name__}")
    try:
        return Observation(agentview, wrist, state, prompt)
    except ValueError as error:
        raise BadRequestError(str(error)) from None


def all_finite(value) -> bool:
    """Whether every number in a decoded message (arrays, scalars, nested maps and lists) is
    finite: what a server must check before it replies."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "fc" or bool(np.all(np.isfinite(value)))
    if isinstance(value, float | np.floating):
        return math.isfinite(value)
    if isinstance(value, Mapping):
        return all(all_finite(item) for item in value.values())
    if isinstance(value, list | tuple):
        return all(all_finite(item) for item in value)
    return True


# ------------------------------------------------------------------ sending with a deadline


def shut_down_socket(connection) -> None:
    """Shut a websockets connection's socket down both ways: a thread blocked sending on it
    (a peer that does not read) or receiving from it is released at once with an error, which
    closing the socket or the connection does not do."""
    with contextlib.suppress(OSError, AttributeError):  # already closed, or no socket
        connection.socket.shutdown(socket.SHUT_RDWR)


def send_within(connection, frame: bytes | str, timeout_s: float) -> None:
    """`connection.send(frame)`, but a send still blocked after `timeout_s` (the peer stopped
    reading and the socket buffers are full) shuts the socket down and raises TimeoutError.
    websockets' send has no timeout of its own and holds the connection's lock meanwhile."""
    state = threading.Lock()
    finished, fired = [False], [False]

    def expire():
        with state:
            if finished[0]:
                return
            fired[0] = True
        shut_down_socket(connection)

    timer = threading.Timer(timeout_s, expire)
    timer.daemon = True
    timer.start()
    try:
        connection.send(frame)
    except (ConnectionClosed, OSError):
        if fired[0]:
            raise TimeoutError(f"the frame was not sent within {timeout_s:g} s") from None
        raise
    finally:
        with state:
            finished[0] = True
        timer.cancel()


__all__ = [
    "ACTIONS_KEY",
    "ATTENTION_KEY",
    "CONTROL_KEY",
    "IMAGE_KEY",
    "MAX_REASON_CHARS",
    "MAX_STATE_MAGNITUDE",
    "OBSERVATION_KEYS",
    "PROMPT_KEY",
    "PROTOCOL_VERSION",
    "REPLY_LIMITS",
    "REQUEST_LIMITS",
    "STATE_KEY",
    "WRIST_IMAGE_KEY",
    "BadRequestError",
    "CodecError",
    "DecodeLimits",
    "all_finite",
    "check_structure",
    "observation_from_wire",
    "observation_to_wire",
    "packb",
    "reason",
    "request_frame_limit",
    "send_within",
    "short",
    "unpackb",
]
