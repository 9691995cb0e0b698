"""pi0.5 chunk latency: lerobot's eager path (eager and SDPA attention) beside the compiled
modes (torch.compile "default", "reduce-overhead", "max-autotune"; one CUDA graph,
"cudagraphs"), side by side in one run: chunk median / p95, peak GPU memory, warm-up time, the
largest action difference from eager in the timed dtype and in a second one, and the one-head
attention extraction.

Builds lerobot's PI05Policy at full size (PaliGemma with Gemma 2B + the Gemma 300M action
expert, 18 layers each, two 224 px cameras, 50-action chunks, 10 denoising steps) with random
weights unless `--pretrained` names a checkpoint (latency does not depend on the weights; the
PaliGemma tokenizer is replaced by a word-level stand-in when no checkpoint is given, which
changes the token ids but not the padded length of 200). Each row wraps the same model in a
Pi05Policy of its own (`compile_mode`, `attention`), warmed up as the run command and the server
warm it up, then times Pi05Policy.infer end to end (pre/post-processing included, CUDA
synchronised) on the same observation and noise, and its attention reader (the compiled modes
use a compiled one-head extractor; the eager path pi05_grid) on that chunk. The reference is
lerobot's eager path in the same dtype. One chunk per row is profiled: the preprocessor alone,
the summed time of the GPU's kernels (kernel events only) and the count of kernel and graph
launches.

    python benchmarks/pi05_latency.py --device cuda --results pi05_latency.json
    python benchmarks/pi05_latency.py --modes eager,cudagraphs,reduce-overhead   # a short lease
    python benchmarks/pi05_latency.py --modes max-autotune --merge --results r.json  # add a row
    python benchmarks/pi05_latency.py --size tiny --device cpu --steps 2 --repeats 3  # a smoke run

`--modes`: comma-separated rows; "eager" and "sdpa" are lerobot's path with that attention
kernel, a compile mode runs with `--compile-attention` unless written MODE/ATTENTION (e.g.
cudagraphs/eager). A mode that fails (e.g. cudagraphs without CUDA) gives a row with its error
and the run goes on. The results file is rewritten after every row, so a run cut short keeps
the rows it finished; `--merge` adds to the rows already in it (inductor's cache in /tmp also
survives between runs of one lease, so a mode compiles faster the second time).
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path

import numpy as np
import torch

from knows_drake.policies.interface import Observation
from knows_drake.policies.pi05 import Pi05Policy, observation_to_batch
from knows_drake.policies.pi05_config import PI05_ATTENTION_KERNELS, PI05_COMPILE_MODES
from knows_drake.policies.pi05_testing import (
    WordTokenizer,
    libero_pi05_config,
    make_pi05_processors,
    tiny_pi05_policy,
)

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
PAPER_TABLE_2 = {"chunk_ms": 243.0, "extraction_ms": 0.8, "gpu": "RTX PRO 6000"}
TARGET = {"chunk_ms": 60.0, "extraction_ms": 0.3}
# Cheap rows first (no compiler), the longest compile last.
DEFAULT_MODES = "eager,sdpa,cudagraphs,reduce-overhead,default,max-autotune"
# Normalisation statistics for random weights (a checkpoint brings its own).
RANDOM_STATS = {
    "observation.state": {"q01": torch.full((8,), -1.0), "q99": torch.full((8,), 1.0)},
    "action": {"q01": torch.full((7,), -1.0), "q99": torch.full((7,), 1.0)},
}
LAUNCHES = ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernelEx")


def random_observation(seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    image = lambda: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # noqa: E731
    return Observation(image(), image(), rng.normal(size=8) * 0.3, INSTRUCTION)


def parse_modes(text: str, compile_attention: str) -> list[tuple[str, str, str]]:
    """'eager,sdpa,cudagraphs/eager' -> [(label, compile mode, attention kernel), ...]."""
    rows = []
    for item in (part.strip() for part in text.split(",") if part.strip()):
        mode, _, attention = item.partition("/")
        if mode in PI05_ATTENTION_KERNELS and not attention:
            rows.append((item, "none", mode))
            continue
        attention = attention or compile_attention
        if mode not in PI05_COMPILE_MODES or mode == "none":
            raise ValueError(f"unknown mode {item!r}: eager, sdpa or one of {PI05_COMPILE_MODES}")
        if attention not in PI05_ATTENTION_KERNELS:
            raise ValueError(f"{item!r}: attention must be one of {PI05_ATTENTION_KERNELS}")
        rows.append((item, mode, attention))
    if len({label for label, _, _ in rows}) != len(rows):
        raise ValueError(f"a mode is named twice in {text!r}")
    return rows


def build_model(size, device, dtype, pretrained, steps):
    """(lerobot PI05Policy, preprocessor, postprocessor, description of the weights)."""
    if pretrained:
        from knows_drake.policies.pi05 import load_pi05_weights, load_processors

        policy = load_pi05_weights(pretrained, device=device, dtype=dtype)
        if steps:
            policy.config.num_inference_steps = steps
        return (*load_processors(pretrained, policy.config), f"checkpoint {pretrained}")
    fields = {"num_inference_steps": steps} if steps else {}
    config = libero_pi05_config(device=device, dtype=dtype, **fields)
    if size == "tiny":
        lerobot_policy = tiny_pi05_policy(config).to(device)
    else:
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        torch.manual_seed(0)
        with torch.device(device):  # draw the 3.6 B random weights on the device itself
            lerobot_policy = PI05Policy(config)
    preprocessor, postprocessor = make_pi05_processors(config, RANDOM_STATS, WordTokenizer())
    return lerobot_policy.eval(), preprocessor, postprocessor, f"random weights ({size})"


def _synchronise(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _release(device: str) -> None:
    """Forget compiled code and CUDA graph pools of the previous row; reset the peak."""
    torch.compiler.reset()
    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def _peak_gib(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None


def _timed(device: str, function, repeats: int, warmup: int) -> tuple[list[float], object]:
    result = None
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
    and the whole chunk under torch.profiler: its wall time beside the summed duration of the
    GPU's kernels (kernel events only, as the profiler table's "Self CUDA time total": the ops
    that launch them report the same time again) and the number of kernel and CUDA-graph
    launches. If the kernels fill only a small part of the wall time, the chunk is bound by
    host work and launches."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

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
    kernel_us = sum(e.self_device_time_total for e in events if e.device_type == DeviceType.CUDA)
    return {
        "preprocess_ms": float(np.median(samples)),
        "profiled_wall_ms": wall_ms,
        "gpu_kernel_ms": kernel_us / 1e3 if device.startswith("cuda") else None,
        "kernel_launches": int(sum(e.count for e in events if e.key in LAUNCHES)),
        "graph_launches": int(sum(e.count for e in events if e.key == "cudaGraphLaunch")),
    }


def wrap(model, mode: str, attention: str, layer: int) -> Pi05Policy:
    lerobot_policy, preprocessor, postprocessor, _ = model
    return Pi05Policy(
        lerobot_policy,
        preprocessor,
        postprocessor,
        hooked_layers=(layer,),
        attention=attention,
        compile_mode=mode,
    )


def reference(model, observation, noise, layer, head):
    """lerobot's eager path: the actions and the (layer, head) grid every row is compared to."""
    policy = wrap(model, "none", "eager", layer)
    try:
        chunk = policy.infer(observation, noise=noise)
        return chunk.actions, policy.attention_reader(layer, head)(chunk, INSTRUCTION)
    finally:
        policy.close()


def measure_row(model, spec, observation, noise, expected, args, layer) -> dict:
    """One row: build (warm-up included), time the chunk, its peak memory, its agreement with
    eager, the extraction, the profiled breakdown."""
    label, mode, attention = spec
    device = args.device
    expected_actions, expected_grid = expected
    _release(device)
    start = time.perf_counter()
    policy = wrap(model, mode, attention, layer)
    try:
        build_s = time.perf_counter() - start
        reader = policy.attention_reader(layer, args.head)
        warmup_peak = _peak_gib(device)
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        samples, chunk = _timed(
            device, lambda: policy.infer(observation, noise=noise), args.repeats, args.warmup
        )
        row = {
            "compile_mode": mode,
            "attention": attention,
            "median_ms": float(np.median(samples)),
            "p95_ms": float(np.percentile(samples, 95)),
            "peak_gpu_gib": _peak_gib(device),
            "warmup_peak_gpu_gib": warmup_peak,
            "build_s": build_s,
            "warmup_s": policy.warmup_s,
            "max_action_diff_vs_eager": float(np.abs(chunk.actions - expected_actions).max()),
        }
        ext, grid = _timed(
            device, lambda: reader(chunk, INSTRUCTION), args.extraction_repeats, args.warmup
        )
        row["extraction"] = {
            "median_ms": float(np.median(ext)),
            "p95_ms": float(np.percentile(ext, 95)),
            "warmup_s": next(iter(policy.extraction_warmup_s.values()), None),
            "grid_shape": list(grid.shape),
            "grid_mass": float(grid.sum()),
            "max_grid_diff_vs_eager": float(np.abs(grid - expected_grid).max()),
        }
        row.update(breakdown(policy, observation, noise, device))
        return row
    finally:
        policy.close()


def check_row(model, spec, observation, noise, expected_actions, layer) -> dict:
    """The second dtype: build, two chunks, the largest action difference from eager."""
    _, mode, attention = spec
    policy = wrap(model, mode, attention, layer)
    try:
        policy.infer(observation, noise=noise)
        actions = policy.infer(observation, noise=noise).actions
        return {
            "max_action_diff": float(np.abs(actions - expected_actions).max()),
            "warmup_s": policy.warmup_s,
        }
    finally:
        policy.close()


def _short(dtype: str) -> str:
    return {"bfloat16": "bf16", "float32": "fp32"}.get(dtype, dtype)


def print_table(results: dict) -> None:
    rows, dtype, check = results["rows"], results["dtype"], results.get("check_dtype")
    print(
        f"pi0.5 ({results['parameters'] / 1e9:.2f} B parameters, {results['weights']}) on "
        f"{results['device']}; {dtype} timed" + (f", {check} checked" if check else "")
    )
    diff = f"|da| {_short(dtype)}"
    check_diff = f"|da| {_short(check)}" if check else ""
    print(
        f"{'mode':24s}{'median ms':>10s}{'p95 ms':>8s}{'peak GiB':>9s}{'warm-up s':>10s}"
        f"{diff:>11s}{check_diff:>11s}{'extract ms':>11s}{'p95':>8s}{'launches':>9s}"
    )
    for label, row in rows.items():
        if "error" in row:
            print(f"{label:24s}  failed: {row['error']}")
            continue
        gib = f"{row['peak_gpu_gib']:.1f}" if row["peak_gpu_gib"] is not None else "-"
        warm = f"{row['warmup_s']:.1f}" if row["warmup_s"] is not None else "-"
        checked = row.get("check", {})
        checked = (
            f"{checked['max_action_diff']:.1e}"
            if "max_action_diff" in checked
            else checked.get("error", "-")[:10]
        )
        ext = row["extraction"]
        launches = row["kernel_launches"] + row["graph_launches"]
        print(
            f"{label:24s}{row['median_ms']:10.1f}{row['p95_ms']:8.1f}{gib:>9s}{warm:>10s}"
            f"{row['max_action_diff_vs_eager']:11.1e}{checked:>11s}{ext['median_ms']:11.3f}"
            f"{ext['p95_ms']:8.3f}{launches:9d}"
        )
    for label, row in rows.items():
        if "error" in row:
            continue
        kernels = f"{row['gpu_kernel_ms']:.1f}" if row["gpu_kernel_ms"] is not None else "-"
        ext = row["extraction"]
        ext_warm = f"{ext['warmup_s']:.1f} s" if ext["warmup_s"] is not None else "none"
        print(
            f"  {label}: preprocessing {row['preprocess_ms']:.1f} ms; profiled chunk "
            f"{row['profiled_wall_ms']:.1f} ms wall, {kernels} ms in GPU kernels, "
            f"{row['kernel_launches']} kernel + {row['graph_launches']} graph launches; "
            f"extraction warm-up {ext_warm}, grid |d| vs eager {ext['max_grid_diff_vs_eager']:.1e}"
        )
    done = {k: v for k, v in rows.items() if "error" not in v}
    fast = [k for k, v in done.items() if v["median_ms"] <= TARGET["chunk_ms"]]
    quick = [k for k, v in done.items() if v["extraction"]["median_ms"] <= TARGET["extraction_ms"]]
    print(
        f"targets: chunk median <= {TARGET['chunk_ms']:.0f} ms: {', '.join(fast) or 'none'}; "
        f"extraction <= {TARGET['extraction_ms']} ms: {', '.join(quick) or 'none'}"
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
    parser.add_argument(
        "--check-dtype", choices=("float32", "bfloat16", "none"), default="float32",
        help="a second dtype in which each row's actions are compared with eager (no timing)",
    )  # fmt: skip
    parser.add_argument("--modes", default=DEFAULT_MODES, help="comma-separated rows (above)")
    parser.add_argument(
        "--compile-attention", choices=PI05_ATTENTION_KERNELS, default="sdpa",
        help="attention kernel of the compiled rows not written MODE/ATTENTION",
    )  # fmt: skip
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls before timing")
    parser.add_argument(
        "--extraction-repeats", type=int, help="timed extractions (default: 5 x --repeats)"
    )
    parser.add_argument(
        "--steps", type=int, help="denoising steps (default: the config's 10; smoke runs only)"
    )
    parser.add_argument("--layer", type=int, default=9, help="expert layer of the grid")
    parser.add_argument("--head", type=int, default=0)
    parser.add_argument("--results", type=Path, help="write the table as JSON here")
    parser.add_argument(
        "--merge", action="store_true", help="keep the rows already in --results (same setup)"
    )
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device here")
    try:
        specs = parse_modes(args.modes, args.compile_attention)
    except ValueError as error:
        parser.error(str(error))
    if args.merge and not args.results:
        parser.error("--merge needs --results")
    if args.extraction_repeats is None:
        args.extraction_repeats = 5 * args.repeats
    check = None if args.check_dtype in ("none", args.dtype) else args.check_dtype
    started = time.perf_counter()
    layer = min(args.layer, 1) if args.size == "tiny" else args.layer  # the tiny one has 2
    model = build_model(args.size, args.device, args.dtype, args.pretrained, args.steps)
    build_s = time.perf_counter() - started
    device_name = (
        torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "CPU"
    )
    results = {
        "rows": {},
        "weights": model[3],
        "device": device_name,
        "dtype": args.dtype,
        "check_dtype": check,
        "parameters": sum(p.numel() for p in model[0].parameters()),
        "layer": layer,
        "head": args.head,
        "repeats": args.repeats,
        "steps": int(model[0].config.num_inference_steps),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "paper": PAPER_TABLE_2,
        "target": TARGET,
    }
    if args.merge and args.results.is_file():
        previous = json.loads(args.results.read_text())
        same = ("weights", "device", "dtype", "layer", "head", "steps")
        if any(previous.get(key) != results[key] for key in same):
            parser.error(f"--merge: {args.results} was measured with another setup")
        results["rows"] = previous["rows"]

    def save():
        if args.results:
            args.results.write_text(json.dumps(results, indent=1))

    observation = random_observation()
    noise = torch.randn(
        (1, model[0].config.chunk_size, model[0].config.max_action_dim),
        generator=torch.Generator().manual_seed(0),
    )
    expected = reference(model, observation, noise, layer, args.head)
    for spec in specs:
        print(f"[{time.perf_counter() - started:6.0f} s] {spec[0]} ...", flush=True)
        try:
            row = measure_row(model, spec, observation, noise, expected, args, layer)
        except Exception as error:  # noqa: BLE001 - a failing mode is a row, the run goes on
            row = {"compile_mode": spec[1], "attention": spec[2], "error": _error(error)}
        results["rows"][spec[0]] = row
        save()
    if check:
        del model, expected
        _release(args.device)
        model = build_model(args.size, args.device, check, args.pretrained, args.steps)
        expected_actions, _ = reference(model, observation, noise, layer, args.head)
        for spec in specs:
            row = results["rows"][spec[0]]
            if "error" in row:
                continue
            print(f"[{time.perf_counter() - started:6.0f} s] {spec[0]} in {check} ...", flush=True)
            _release(args.device)
            try:
                row["check"] = check_row(model, spec, observation, noise, expected_actions, layer)
            except Exception as error:  # noqa: BLE001
                row["check"] = {"error": _error(error)}
            row["check"]["dtype"] = check
            save()
    print_table(results)
    print(
        f"(model built in {build_s:.0f} s; expert layer {layer}, head {args.head}; "
        f"{results['steps']} denoising steps; run {time.perf_counter() - started:.0f} s)"
    )
    return 0


def _error(error: Exception) -> str:
    return f"{type(error).__name__}: {error}"[:400]


if __name__ == "__main__":
    raise SystemExit(main())
