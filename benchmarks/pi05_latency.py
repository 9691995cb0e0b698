"""pi0.5 chunk latency with lerobot's eager attention vs fused SDPA, attention-extraction
overhead and GPU memory (beside the paper's Table 2).

Builds lerobot's PI05Policy at full size (PaliGemma with Gemma 2B + the Gemma 300M action
expert, 18 layers each, two 224 px cameras, 50-action chunks, 10 denoising steps) with random
weights unless `--pretrained` names a checkpoint (latency does not depend on the weights; the
PaliGemma tokenizer is replaced by a word-level stand-in when no checkpoint is given, which
changes the token ids but not the padded length of 200). For each attention implementation
it times Pi05Policy.infer end to end (pre/post-processing included, CUDA synchronised), the
peak GPU memory of a chunk, and the largest action difference from eager on the same noise;
then one (layer, head) grid recomputed from the hooked layer inputs (pi05_grid).

    python benchmarks/pi05_latency.py --device cuda --results pi05_latency.json
    python benchmarks/pi05_latency.py --size tiny --device cpu --repeats 2   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from knows_drake.attention.extraction import pi05_grid
from knows_drake.policies.interface import Observation
from knows_drake.policies.pi05 import Pi05Policy
from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS
from knows_drake.policies.pi05_testing import (
    WordTokenizer,
    libero_pi05_config,
    make_pi05_processors,
    tiny_pi05_policy,
)

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
PAPER_TABLE_2 = {"chunk_ms": 243.0, "extraction_ms": 0.8, "gpu": "RTX PRO 6000"}
# Normalisation statistics for random weights (a checkpoint brings its own).
RANDOM_STATS = {
    "observation.state": {"q01": torch.full((8,), -1.0), "q99": torch.full((8,), 1.0)},
    "action": {"q01": torch.full((7,), -1.0), "q99": torch.full((7,), 1.0)},
}


def random_observation(seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8) * 0.3, INSTRUCTION)


def build_policy(size: str, device: str, dtype: str, pretrained: str | None, layer: int):
    """(Pi05Policy hooked at `layer`, description of the weights)."""
    if pretrained:
        policy = Pi05Policy.from_pretrained(
            pretrained, device=device, dtype=dtype, hooked_layers=(layer,)
        )
        return policy, f"checkpoint {pretrained}"
    config = libero_pi05_config(device=device, dtype=dtype)
    if size == "tiny":
        lerobot_policy = tiny_pi05_policy(config).to(device)
    else:
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        torch.manual_seed(0)
        with torch.device(device):  # draw the 3.6 B random weights on the device itself
            lerobot_policy = PI05Policy(config)
    preprocessor, postprocessor = make_pi05_processors(config, RANDOM_STATS, WordTokenizer())
    policy = Pi05Policy(lerobot_policy, preprocessor, postprocessor, hooked_layers=(layer,))
    return policy, f"random weights ({size})"


def _synchronise(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _timed(device: str, function, repeats: int, warmup: int) -> tuple[list[float], object]:
    for _ in range(warmup):
        result = function()
    samples = []
    for _ in range(repeats):
        _synchronise(device)
        start = time.perf_counter()
        result = function()
        _synchronise(device)
        samples.append((time.perf_counter() - start) * 1e3)
    return samples, result


def breakdown(policy: Pi05Policy, observation: Observation, noise, device: str) -> dict:
    """Where one chunk's time goes: the preprocessor (tokens, resize, normalisation) alone,
    and the whole chunk under torch.profiler: its wall time beside the time the GPU spent in
    kernels and the number of kernel launches. If the kernels fill only a small part of the
    wall time, the chunk is bound by host work and launches, which a faster attention kernel
    cannot shorten."""
    from torch.profiler import ProfilerActivity, profile

    from knows_drake.policies.pi05 import observation_to_batch

    resolution = policy.config.image_resolution[0]
    samples, _ = _timed(
        device,
        lambda: policy.preprocessor(observation_to_batch(observation, image_size=resolution)),
        5,
        1,
    )
    activities = [ProfilerActivity.CPU]
    if device.startswith("cuda"):
        activities.append(ProfilerActivity.CUDA)
    with profile(activities=activities) as profiler:
        _synchronise(device)
        start = time.perf_counter()
        policy.infer(observation, noise=noise)
        _synchronise(device)
        wall_ms = (time.perf_counter() - start) * 1e3
    events = profiler.key_averages()
    device_us = sum(
        getattr(e, "self_device_time_total", getattr(e, "self_cuda_time_total", 0.0))
        for e in events
    )
    return {
        "preprocess_ms": float(np.median(samples)),
        "profiled_wall_ms": wall_ms,
        "gpu_kernel_ms": device_us / 1e3 if device.startswith("cuda") else None,
        "kernel_launches": int(
            sum(e.count for e in events if e.key in ("cudaLaunchKernel", "cuLaunchKernel"))
        ),
    }


def measure(policy: Pi05Policy, *, device: str, repeats: int, warmup: int, layer: int, head: int):
    """Rows of the table: one per attention implementation, plus the extraction."""
    observation = random_observation()
    noise = policy.next_noise()
    rows, actions = {}, {}
    for attention in PI05_ATTENTION_KERNELS[::-1]:  # eager first: the reference
        policy.attention = attention
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        samples, chunk = _timed(
            device, lambda: policy.infer(observation, noise=noise), repeats, warmup
        )
        actions[attention] = chunk.actions
        rows[attention] = {
            "median_ms": float(np.median(samples)),
            "p95_ms": float(np.percentile(samples, 95)),
            "peak_gpu_gib": (
                torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None
            ),
            "max_action_diff_vs_eager": float(np.abs(chunk.actions - actions["eager"]).max()),
            **breakdown(policy, observation, noise, device),
        }
    samples, grid = _timed(
        device, lambda: pi05_grid(policy.model, chunk, layer, head), repeats * 5, warmup
    )
    rows["extraction"] = {
        "median_ms": float(np.median(samples)),
        "p95_ms": float(np.percentile(samples, 95)),
        "grid_shape": list(grid.shape),
        "grid_mass": float(grid.sum()),
    }
    return rows


def print_table(rows: dict, *, weights: str, device_name: str, parameters: int) -> None:
    print(f"pi0.5 ({parameters / 1e9:.2f} B parameters, {weights}) on {device_name}")
    print(f"{'':28s}{'median ms':>11s}{'p95 ms':>9s}{'peak GiB':>10s}{'max |da|':>10s}")
    for attention in PI05_ATTENTION_KERNELS[::-1]:
        row = rows[attention]
        gib = f"{row['peak_gpu_gib']:.1f}" if row["peak_gpu_gib"] is not None else "-"
        print(
            f"{'chunk, ' + attention:28s}{row['median_ms']:11.1f}{row['p95_ms']:9.1f}"
            f"{gib:>10s}{row['max_action_diff_vs_eager']:10.1e}"
        )
    for attention in PI05_ATTENTION_KERNELS[::-1]:
        row = rows[attention]
        kernels = f"{row['gpu_kernel_ms']:.1f}" if row["gpu_kernel_ms"] is not None else "-"
        print(
            f"  {attention}: preprocessing {row['preprocess_ms']:.1f} ms; profiled chunk "
            f"{row['profiled_wall_ms']:.1f} ms wall, {kernels} ms in GPU kernels, "
            f"{row['kernel_launches']} kernel launches"
        )
    extraction = rows["extraction"]
    print(f"{'extraction, one head':28s}{extraction['median_ms']:11.2f}{extraction['p95_ms']:9.2f}")
    ratio = extraction["median_ms"] / rows["sdpa"]["median_ms"]
    print(
        f"fused speed-up {rows['eager']['median_ms'] / rows['sdpa']['median_ms']:.2f}x; "
        f"extraction {100 * ratio:.2f} % of a fused chunk"
    )
    paper = PAPER_TABLE_2
    print(
        f"paper (Table 2, {paper['gpu']}): {paper['chunk_ms']} ms per chunk, "
        f"{paper['extraction_ms']} ms extraction"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", choices=("full", "tiny"), default="full")
    parser.add_argument("--pretrained", help="a pi0.5 checkpoint folder or hub id")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--layer", type=int, default=9, help="expert layer of the grid")
    parser.add_argument("--head", type=int, default=0)
    parser.add_argument("--results", type=Path, help="write the table as JSON here")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device here")
    started = time.perf_counter()
    layer = min(args.layer, 1) if args.size == "tiny" else args.layer  # the tiny one has 2
    policy, weights = build_policy(args.size, args.device, args.dtype, args.pretrained, layer)
    build_s = time.perf_counter() - started
    parameters = sum(p.numel() for p in policy.policy.parameters())
    rows = measure(
        policy, device=args.device, repeats=args.repeats, warmup=args.warmup, layer=layer,
        head=args.head,
    )  # fmt: skip
    device_name = (
        torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "CPU"
    )
    print_table(rows, weights=weights, device_name=device_name, parameters=parameters)
    print(f"(model built in {build_s:.0f} s; dtype {args.dtype}; expert layer {layer})")
    if args.results:
        args.results.write_text(
            json.dumps(
                {
                    "rows": rows,
                    "weights": weights,
                    "device": device_name,
                    "dtype": args.dtype,
                    "parameters": parameters,
                    "layer": layer,
                    "head": args.head,
                    "repeats": args.repeats,
                    "paper": PAPER_TABLE_2,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
