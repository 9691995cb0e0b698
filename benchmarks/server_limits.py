"""The policy server under hostile or stuck clients: its peak memory per request family, and how
long Ctrl-C takes to stop it with stuck clients connected (printed tables).

Memory: each request family runs against a fresh server process serving a stub policy (zero
actions, a 16 x 16 grid: the server's own costs, not a model's), so that the process's peak
resident memory (VmHWM) is that family's. `--clients` connections send `--requests` frames
each, concurrently, each frame as large as the server takes (its metadata's
max_message_bytes, capped at `--frame-mb`); the table gives the peak minus the resident memory
after one normal request. Families:

    observation     valid observations of the largest images taken (the normal working set)
    empty maps      msgpack arrays of empty maps (77 bytes of Python objects per frame byte)
    nil lists       msgpack arrays of nils (8 bytes of pointers per frame byte)
    long prompt     a valid observation whose prompt fills the frame
    deep nesting    one-element lists nested as deep as the frame allows
    oversize        frames of twice the limit
    unread replies  normal requests sent back to back by clients that never read a reply

Stopping: the real command (`python -m knows_drake.policies.server --policy house --port 0`)
gets SIGINT with a stuck client connected: idle; having sent observations back to back without
reading a reply; having sent 150 kB control strings without reading (an error reply that
echoed them would block the server's send); half-way through a frame; connected but not past
the handshake; or none, SIGINT as soon as it says it serves. The table gives the seconds until
it exited (killed after 30 s).

    python benchmarks/server_limits.py                         # 8 clients, 512 px frames
    python benchmarks/server_limits.py --image-size 128        # the house VLA's frames
    PYTHONPATH=<an older tree> python benchmarks/server_limits.py --clients 2 --frame-mb 4
"""

from __future__ import annotations

import argparse
import base64
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.sync.client import connect

from knows_drake.policies.interface import ActionChunk
from knows_drake.policies.server import PolicyServer

try:
    from knows_drake.policies.wire import packb, unpackb
except ImportError:  # a tree from before the wire module, for comparison
    from knows_drake.policies.server import packb, unpackb

FAMILIES = (
    "observation",
    "empty maps",
    "nil lists",
    "long prompt",
    "deep nesting",
    "oversize",
    "unread replies",
)
STUCK_CASES = (
    "no client",
    "idle client",
    "unread replies",
    "unread errors",
    "mid-frame",
    "mid-handshake",
    "SIGINT at once",
)

# ------------------------------------------------------------------ the stub server process


class StubPolicy:
    """Zero actions and a uniform grid: the server's costs without a model's."""

    chunk_length = 8

    def reset(self):
        pass

    def infer(self, observation):
        return ActionChunk(np.zeros((self.chunk_length, 7)))

    def attention_reader(self, layer=None, head=None, camera="agentview"):
        return lambda chunk, instruction: np.full((16, 16), 1 / 256)


def serve_stub(image_size: int | None) -> None:
    """Serves StubPolicy on a free port; prints `serving on URI`; stops on SIGINT."""
    policy = StubPolicy()
    size = (image_size, image_size) if image_size else None
    try:
        server = PolicyServer(policy, attention_unit=(0, 0), image_size=size)
    except TypeError:  # an older server: attention given as the reader itself
        server = PolicyServer(policy, attention=policy.attention_reader(), image_size=size)
    print(f"serving on {server.uri}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


# ------------------------------------------------------------------ clients


def websocket_frame(payload: bytes) -> bytes:
    """One masked binary client frame."""
    size = len(payload)
    if size < 126:
        header = bytes([0x82, 0x80 | size])
    elif size < 2**16:
        header = bytes([0x82, 0x80 | 126]) + size.to_bytes(2, "big")
    else:
        header = bytes([0x82, 0x80 | 127]) + size.to_bytes(8, "big")
    mask = os.urandom(4)
    data = np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), size)
    return header + mask + data.tobytes()


def raw_client(host: str, port: int) -> socket.socket:
    """A socket past the websocket handshake that reads nothing more (receive buffer small)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(10)
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    return sock


def observation_frame(side: int, prompt: str = "pick up the black bowl") -> bytes:
    image = np.zeros((side, side, 3), np.uint8)
    return packb(
        {
            "observation/image": image,
            "observation/wrist_image": image,
            "observation/state": np.zeros(8, np.float32),
            "prompt": prompt,
        }
    )


def family_frame(family: str, limit: int, side: int) -> bytes:
    """The largest frame of `family` within `limit` bytes."""
    if family in ("observation", "unread replies"):
        return observation_frame(side)
    if family == "empty maps":
        count = limit - 5
        return b"\xdd" + count.to_bytes(4, "big") + b"\x80" * count
    if family == "nil lists":
        count = limit - 5
        return b"\xdd" + count.to_bytes(4, "big") + b"\xc0" * count
    if family == "long prompt":
        base = len(observation_frame(side, ""))
        return observation_frame(side, "x" * max(limit - base - 16, 1))
    if family == "deep nesting":
        return b"\x91" * (limit - 1) + b"\xc0"
    if family == "oversize":
        return b"\xc0" * (2 * limit)
    raise ValueError(family)


def client_run(uri: str, frame: bytes, requests: int, read: bool) -> None:
    for _ in range(requests):
        try:
            with connect(uri, max_size=None, open_timeout=10) as connection:
                connection.recv(timeout=10)
                for _ in range(requests):
                    connection.send(frame)
                    if read:
                        connection.recv(timeout=30)
            return
        except (ConnectionClosed, InvalidHandshake, TimeoutError, OSError):
            time.sleep(0.05)  # e.g. an oversize frame closed it, or the server is full: again
            continue


def peak_kb(pid: int, field: str = "VmHWM") -> int:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} for {pid}")


def start_server(command: list[str]) -> tuple[subprocess.Popen, str]:
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env=os.environ | {"OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    line = process.stdout.readline()
    if not line.startswith("serving on "):
        process.kill()
        process.wait(10)
        raise RuntimeError(f"the server did not start: {line!r}")
    return process, line.split()[-1]


def stop_process(process: subprocess.Popen, timeout_s: float = 30.0) -> float | None:
    """Seconds from SIGINT until `process` exited; None if it had to be killed."""
    start = time.monotonic()
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout_s)
        return time.monotonic() - start
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)
        return None


def measure_family(family: str, arguments) -> dict:
    command = [sys.executable, __file__, "--serve"]
    if arguments.image_size:
        command += ["--image-size", str(arguments.image_size)]
    process, uri = start_server(command)
    try:
        with connect(uri, max_size=None) as connection:
            metadata = unpackb(connection.recv(timeout=10))
            side = arguments.image_size or 512
            connection.send(observation_frame(side))
            connection.recv(timeout=10)
        time.sleep(0.2)
        idle = peak_kb(process.pid, "VmRSS")
        limit = min(metadata.get("max_message_bytes") or 2**62, int(arguments.frame_mb * 2**20))
        frame = family_frame(family, limit, side)
        read = family != "unread replies"
        threads = [
            threading.Thread(
                target=client_run, args=(uri, frame, arguments.requests, read), daemon=True
            )
            for _ in range(arguments.clients)
        ]
        start = time.monotonic()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(max(1.0, 120 - (time.monotonic() - start)))
        elapsed = time.monotonic() - start
        peak = peak_kb(process.pid)
    finally:
        stopped = stop_process(process)
    return {
        "family": family,
        "frame_bytes": len(frame),
        "limit": metadata.get("max_message_bytes"),
        "peak_mb": (peak - idle) / 1024,
        "seconds": elapsed,
        "stopped_s": stopped,
    }


def measure_stop(case: str) -> float | None:
    command = [sys.executable, "-m", "knows_drake.policies.server", "--policy", "house"]
    process, uri = start_server(command + ["--port", "0"])
    host, port = uri.removeprefix("ws://").rsplit(":", 1)
    peers = []
    try:
        if case == "SIGINT at once":
            return stop_process(process)
        if case == "idle client":
            peers.append(raw_client(host, int(port)))
        elif case == "unread replies":
            peer = raw_client(host, int(port))
            peers.append(peer)
            frame = websocket_frame(observation_frame(128))
            peer.settimeout(2)
            try:
                for _ in range(2000):  # until the server stops reading (its replies pile up)
                    peer.sendall(frame)
            except (TimeoutError, OSError):
                pass
        elif case == "unread errors":  # requests whose error reply might echo them
            peer = raw_client(host, int(port))
            peers.append(peer)
            frame = websocket_frame(packb({"control": "x" * 150_000}))
            peer.settimeout(2)
            try:
                for _ in range(100):
                    peer.sendall(frame)
            except (TimeoutError, OSError):
                pass
        elif case == "mid-frame":
            peer = raw_client(host, int(port))
            peers.append(peer)
            peer.sendall(websocket_frame(observation_frame(128))[:1000])
        elif case == "mid-handshake":
            peers.append(socket.create_connection((host, int(port)), timeout=10))
        time.sleep(0.5)
        return stop_process(process)
    finally:
        for peer in peers:
            peer.close()
        if process.poll() is None:
            process.kill()
            process.wait(10)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=10, help="frames per client")
    parser.add_argument("--frame-mb", type=float, default=64.0, help="cap on the frame size")
    parser.add_argument("--image-size", type=int, help="the policy's image size (default: any)")
    parser.add_argument("--families", nargs="*", default=FAMILIES, choices=FAMILIES)
    parser.add_argument("--stop-cases", nargs="*", default=STUCK_CASES, choices=STUCK_CASES)
    parser.add_argument("--sigint-repeats", type=int, default=5)
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    arguments = parser.parse_args(argv)
    if arguments.serve:
        serve_stub(arguments.image_size)
        return

    if arguments.families:
        print(f"peak server memory, {arguments.clients} clients x {arguments.requests} frames")
        print(f"{'family':<16}{'frame (B)':>12}{'limit (B)':>12}{'peak (MB)':>11}{'time (s)':>10}")
        for family in arguments.families:
            row = measure_family(family, arguments)
            print(
                f"{row['family']:<16}{row['frame_bytes']:>12}{row['limit'] or '-':>12}"
                f"{row['peak_mb']:>11.1f}{row['seconds']:>10.1f}",
                flush=True,
            )
    if arguments.stop_cases:
        print("\nSIGINT to exit, python -m knows_drake.policies.server --policy house")
        print(f"{'case':<16}{'seconds':>10}")
        for case in arguments.stop_cases:
            repeats = arguments.sigint_repeats if case == "SIGINT at once" else 1
            times = [measure_stop(case) for _ in range(repeats)]
            shown = ["killed at 30" if t is None else f"{t:.2f}" for t in times]
            print(f"{case:<16}{', '.join(shown):>10}", flush=True)


if __name__ == "__main__":
    main()
