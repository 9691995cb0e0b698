"""Chunk inference latency of the house VLA (one observation -> H actions), per device.

Times HouseVlaPolicy.infer end to end (image upload and tokenising included), either of a
checkpoint (`--checkpoint house` = the one shipped in the package) or of a randomly initialised
model of the given size (latency does not depend on the weights). Also prints the amortised
cost per control step when `--actions-per-chunk` actions of each chunk are executed.

    python benchmarks/policy_latency.py --checkpoint house    # CPU, and CUDA if present
    python benchmarks/policy_latency.py --width 256 --layers 6 --image-size 224
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from knows_drake.evaluation.latency import INSTRUCTION, random_observation
from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.loading import default_actions_per_chunk


def measure(model: HouseVla, device: str, repeats: int, hooked: bool) -> tuple[float, float]:
    config = model.config
    policy = HouseVlaPolicy(
        copy.deepcopy(model), device=device, hooked_layers=[config.layers - 1] if hooked else []
    )
    observation = random_observation(config.image_size)
    for _ in range(5):  # warm-up (kernel selection, allocator)
        policy.infer(observation)
    samples = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        policy.infer(observation)  # returns host numpy actions: includes the device sync
        samples.append(time.perf_counter() - start)
    ms = np.array(samples) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 95))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--chunk", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--checkpoint", help="'house' (shipped) or a checkpoint folder")
    parser.add_argument("--actions-per-chunk", type=int, default=default_actions_per_chunk("house"))
    args = parser.parse_args(argv)
    from knows_drake.policies.house_vla import build_vocabulary, load_house_policy

    if args.checkpoint:
        model = load_house_policy(None if args.checkpoint == "house" else args.checkpoint).model
        source = f"checkpoint {args.checkpoint}"
    else:
        torch.manual_seed(0)
        model = HouseVla(
            HouseVlaConfig.for_image_size(
                args.image_size, width=args.width, layers=args.layers, heads=args.heads,
                chunk=args.chunk, vocabulary=build_vocabulary([INSTRUCTION]),
            )
        )  # fmt: skip
        source = "random weights"
    config = model.config
    parameters = sum(p.numel() for p in model.parameters())
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "none"
    print(
        f"house VLA ({source}): {parameters / 1e6:.2f} M parameters, width {config.width}, "
        f"{config.layers} layers, {config.prefix_length + config.chunk} tokens, chunk H = "
        f"{config.chunk}; {torch.get_num_threads()} CPU threads; GPU: {gpu}"
    )
    print(
        "| device | hooks | chunk median / p95 (ms) | per control step at "
        f"{args.actions_per_chunk} actions per chunk (ms) |"
    )
    print("|---|---|---|---|")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for hooked in (False, True):
            median, p95 = measure(model, device, args.repeats, hooked)
            print(
                f"| {device} | {'last layer' if hooked else 'none'} | {median:.2f} / {p95:.2f} | "
                f"{median / args.actions_per_chunk:.2f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
