"""Policy servers on a Ray cluster: one websocket policy server (knows_drake.policies.server)
per GPU, each inside a Ray actor that holds the GPU, for policies too big to load in every
episode worker (pi0.5). The episodes reach them as ws:// policies (EvaluationOptions'
`policy_servers`, handed out round-robin); the house VLA and the expert need none.
"""

from __future__ import annotations

import socket
import threading
import time

from knows_drake.policies import server


class _PolicyServerActor:
    """Runs the server's command line in a thread of this actor's process, so that it lives and
    dies with the actor (and holds the actor's GPU: Ray sets CUDA_VISIBLE_DEVICES)."""

    def __init__(self, argv: list[str], startup_timeout_s: float):
        import ray  # lazy: Ray is optional, not a dependency

        with socket.socket() as probe:  # a free port on this node
            probe.bind(("", 0))
            self.port = probe.getsockname()[1]
        self.failure: BaseException | None = None

        def serve():
            try:
                server.main([*argv, "--host", "0.0.0.0", "--port", str(self.port)])
            except BaseException as error:  # noqa: BLE001 - reported by url()
                self.failure = error

        threading.Thread(target=serve, name="policy-server", daemon=True).start()
        self.host = ray.util.get_node_ip_address()
        deadline = time.monotonic() + startup_timeout_s
        while self.failure is None and time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.2)
        reason = self.failure or TimeoutError(f"no server after {startup_timeout_s:.0f} s")
        raise RuntimeError(f"policy server {' '.join(argv)} did not start: {reason!r}")

    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"


def start_policy_servers(
    policy: str,
    count: int,
    *,
    gpus_per_server: float = 1.0,
    server_args: tuple[str, ...] = (),
    startup_timeout_s: float = 600.0,
):
    """Starts `count` servers of `policy` (a house-VLA or pi0.5 name the server accepts) as Ray
    actors of `gpus_per_server` GPUs each, in this process's Ray session, and returns (actors,
    their ws:// URLs). `server_args`: more of the server's flags (e.g. --attention-layer 9
    --attention-head 0). The servers go when the actors do (`ray.kill`, or the session's end)."""
    import ray  # lazy: Ray is optional, not a dependency

    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    actor = ray.remote(num_cpus=1, num_gpus=gpus_per_server)(_PolicyServerActor)
    argv = ["--policy", policy, *server_args]
    if gpus_per_server > 0 and "--device" not in server_args:
        argv += ["--device", "cuda"]
    actors = [actor.remote(argv, startup_timeout_s) for _ in range(count)]
    return actors, ray.get([a.url.remote() for a in actors])
