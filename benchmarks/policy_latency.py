"""Chunk inference latency of the house VLA (one observation -> H actions), per device and
compile mode, side by side in one run.

Times HouseVlaPolicy.infer end to end (image upload and tokenising included), either of a
checkpoint (`--checkpoint house` = the one shipped in the package) or of a randomly initialised
model of the given size (latency does not depend on the weights), and one head's attention
extraction (the policy's attention_reader on that chunk), every setting timed in turn with
the others (so that a busy host slows them alike). Each `--modes` entry is a compile
mode of HouseVlaPolicy ("none": the eager forward with hooks; "default", "reduce-overhead",
"max-autotune": torch.compile; "cudagraphs": one CUDA graph, CUDA only), with its warm-up time
and its largest action difference from the eager chunk of the same observation. Also prints the
amortised cost per control step when `--actions-per-chunk` actions of each chunk are executed.

    python benchmarks/policy_latency.py --checkpoint house    # CPU, and CUDA if present
    python benchmarks/policy_latency.py --checkpoint house --devices cuda \
        --modes none,cudagraphs,reduce-overhead
    python benchmarks/policy_latency.py --width 256 --layers 6 --image-size 224
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from knows_drake.evaluation.latency import INSTRUCTION, random_observation
from knows_drake.policies.compiled_calls import COMPILE_MODES
from knows_drake.policies.house_vla import HouseVla, HouseVlaConfig, HouseVlaPolicy
from knows_drake.policies.loading import default_actions_per_chunk


def _timed_round_robin(calls: dict, device: str, repeats: int) -> dict[str, np.ndarray]:
    """Milliseconds of `repeats` calls of each of `calls` (name -> callable), taken in turn, so
    that a busy host slows them alike; after 5 warm-up calls each (kernel selection, allocator)."""
    for call in calls.values():
        for _ in range(5):
            call()
    samples = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            start = time.perf_counter()
            call()  # returns host numpy: includes the device sync
            samples[name].append(time.perf_counter() - start)
    return {name: np.array(times) * 1e3 for name, times in samples.items()}


def measure(model: HouseVla, device: str, repeats: int, settings) -> list[dict]:
    """Per (compile mode, hooked) of `settings`, timed side by side on `device`: chunk median /
    p95 ms and its ratio to the eager unhooked chunk, extraction median ms (hooked only),
    warm-up s and the largest action difference from the eager chunk."""
    config = model.config
    layer = config.layers - 1
    head = 0 if config.attention_head is None else config.attention_head
    observation = random_observation(config.image_size)
    eager = HouseVlaPolicy(copy.deepcopy(model), device=device)
    reference = eager.infer(observation)
    rows, chunks, extractions = [], {"eager": lambda: eager.infer(observation)}, {}
    for mode, hooked in settings:
        policy = HouseVlaPolicy(
            copy.deepcopy(model), device=device, hooked_layers=[layer] if hooked else [],
            compile_mode=mode,
        )  # fmt: skip
        chunk = policy.infer(observation)
        name = f"{mode}, {hooked}"
        chunks[name] = lambda policy=policy: policy.infer(observation)
        if hooked:
            read = policy.attention_reader(layer, head)
            extractions[name] = lambda read=read, chunk=chunk: read(chunk, INSTRUCTION)
        rows.append(
            {
                "name": name, "mode": mode, "hooked": hooked, "warmup_s": policy.warmup_s,
                "action_error": float(np.abs(chunk.actions - reference.actions).max()),
            }
        )  # fmt: skip
    chunk_ms = _timed_round_robin(chunks, device, repeats)
    extraction_ms = _timed_round_robin(extractions, device, repeats)
    for row in rows:
        ms = chunk_ms[row["name"]]
        row["chunk_ms"] = (float(np.median(ms)), float(np.percentile(ms, 95)))
        row["ratio"] = float(np.median(ms / chunk_ms["eager"]))
        if row["hooked"]:
            row["extraction_ms"] = float(np.median(extraction_ms[row["name"]]))
    return rows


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
    parser.add_argument(
        "--modes",
        default="none",
        help=f"compile modes, comma-separated ({', '.join(COMPILE_MODES)})",
    )
    parser.add_argument("--devices", default="cpu,cuda", help="cpu, cuda (where present)")
    args = parser.parse_args(argv)
    modes = args.modes.split(",")
    unknown = [mode for mode in modes if mode not in COMPILE_MODES]
    if unknown:
        parser.error(f"--modes: unknown {unknown}; choose from {', '.join(COMPILE_MODES)}")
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
        "| device | mode | hooks | chunk median / p95 (ms) | vs eager (median ratio) | extraction "
        "median (ms) | warm-up (s) | max action diff vs eager | per control step at "
        f"{args.actions_per_chunk} actions (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    devices = [d for d in args.devices.split(",") if d == "cpu" or torch.cuda.is_available()]
    for device in devices:
        settings = [
            (mode, hooked)
            for mode in modes
            if not (mode == "cudagraphs" and device == "cpu")  # a CUDA graph needs CUDA
            for hooked in ((False, True) if mode == "none" else (True,))
        ]
        for row in measure(model, device, args.repeats, settings):
            median, p95 = row["chunk_ms"]
            extraction = f"{row['extraction_ms']:.3f}" if row["hooked"] else "-"
            warmup = "-" if row["warmup_s"] is None else f"{row['warmup_s']:.1f}"
            print(
                f"| {device} | {row['mode']} | {'last layer' if row['hooked'] else 'none'} | "
                f"{median:.2f} / {p95:.2f} | {row['ratio']:.2f} | {extraction} | {warmup} | "
                f"{row['action_error']:.1e} | {median / args.actions_per_chunk:.2f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
