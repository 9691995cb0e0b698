"""Attention-extraction overhead on the house VLA: one (layer, head) grid recomputed from the
hooked layer input, against the chunk inference that produced that input, per device.

The extraction (knows_drake.attention.extraction.extract_grid) re-runs one layer's input norm
and q/k projections and one head's softmax over the action queries; the forward pass keeps its
fused attention. Also times all_grids (every layer and head, the head-selection cost) on a
policy with every layer hooked. Randomly initialised weights: timing does not depend on them.
The paper reports 0.8 ms extraction against a 243 ms pi0.5 forward pass.

    python benchmarks/attention_overhead.py                  # CPU, and CUDA if present
    python benchmarks/attention_overhead.py --device cpu --repeats 200 --threads 1
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from knows_drake.attention.extraction import all_grids, extract_grid
from knows_drake.evaluation.latency import INSTRUCTION, random_observation
from knows_drake.policies.house_vla import (
    HouseVla,
    HouseVlaConfig,
    HouseVlaPolicy,
    build_vocabulary,
)


def timings(function, device: str, warmup: int, repeats: int) -> np.ndarray:
    """Milliseconds per call after `warmup` untimed calls (kernel selection, allocator). The
    timed functions return host arrays, so each sample includes the device synchronisation."""
    for _ in range(warmup):
        function()
    samples = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        function()
        samples.append(time.perf_counter() - start)
    return np.array(samples) * 1e3


def measure(config: HouseVlaConfig, device: str, args) -> dict[str, np.ndarray]:
    torch.manual_seed(0)
    model = HouseVla(config)
    every_layer = copy.deepcopy(model)  # its own hooks: the timed policy hooks one layer only
    policy = HouseVlaPolicy(model, device=device, hooked_layers=[args.layer])
    policy_all = HouseVlaPolicy(every_layer, device=device, hooked_layers=range(config.layers))
    observation = random_observation(config.image_size, INSTRUCTION)
    chunk, chunk_all = policy.infer(observation), policy_all.infer(observation)
    return {
        "infer": timings(lambda: policy.infer(observation), device, args.warmup, args.repeats),
        "grid": timings(
            lambda: extract_grid(policy.model, chunk, INSTRUCTION, args.layer, args.head),
            device,
            args.warmup,
            args.repeats,
        ),
        "all": timings(
            lambda: all_grids(policy_all.model, chunk_all, INSTRUCTION),
            device,
            args.warmup,
            args.repeats,
        ),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--layer", type=int, default=None, help="default: the last layer")
    parser.add_argument("--head", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = HouseVlaConfig.for_image_size(128, vocabulary=build_vocabulary([INSTRUCTION]))
    if args.layer is None:
        args.layer = config.layers - 1
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available")
    devices = {"auto": ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])}.get(
        args.device, [args.device]
    )
    parameters = sum(p.numel() for p in HouseVla(config).parameters())
    print(
        f"house VLA (default size): {parameters / 1e6:.2f} M parameters, "
        f"{config.prefix_length + config.chunk} tokens, {config.layers} layers x "
        f"{config.heads} heads ({config.kv_heads} KV), chunk H = {config.chunk}; grid: layer "
        f"{args.layer}, head {args.head}, agentview {config.grid('agentview')}^2; "
        f"{args.repeats} repeats after {args.warmup} warm-up; {torch.get_num_threads()} CPU "
        f"threads"
    )
    print(
        "| device | chunk inference median / p95 (ms) | one grid median / p95 (ms) | "
        "grid / inference | all grids median (ms) |"
    )
    print("|---|---|---|---|---|")
    for device in devices:
        ms = measure(config, device, args)
        infer, grid = np.median(ms["infer"]), np.median(ms["grid"])
        print(
            f"| {device} | {infer:.2f} / {np.percentile(ms['infer'], 95):.2f} | "
            f"{grid:.3f} / {np.percentile(ms['grid'], 95):.3f} | {100 * grid / infer:.1f} % "
            f"(1 : {infer / grid:.0f}) | {np.median(ms['all']):.3f} |"
        )
    print("paper (pi0.5): 0.8 ms extraction / 243 ms forward = 0.3 % (1 : 304)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
