"""The learned segmenter's network, alone, per frame on a device: the GPU share of
LearnedSegmenter.segment (its instance step runs on the CPU after it; perception_accuracy.py
times the whole call).

Only torch and numpy are imported, so that it runs on a GPU host without the rest of the stack:
the network module is loaded from its file, not through knows_drake.perception (which imports
the tracker's compiled kernels).

    python benchmarks/segmenter_latency.py --device cuda
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def segmenter_net_module():
    path = ROOT / "knows_drake" / "perception" / "segmenter_net.py"
    spec = importlib.util.spec_from_file_location("segmenter_net", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def time_network(net, network, device: str, batch: int, size: int, iterations: int):
    """Wall time [s] of each forward pass and argmax on `batch` uint8 frames, transfer from host
    memory included, as segment() does (`net`: the segmenter_net module)."""
    frames = np.random.default_rng(0).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
    times = []
    with torch.inference_mode():
        for i in range(iterations + 20):
            start = time.perf_counter()
            classes = network(net.rgb_to_tensor(frames, device)).argmax(dim=1).to("cpu")
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if i >= 20:  # warm-up
                times.append(time.perf_counter() - start)
            assert classes.shape == (batch, size, size)
    return np.asarray(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--weights", type=Path, default=ROOT / "knows_drake/perception/weights/segmenter.pt"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--results", type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    net = segmenter_net_module()
    network, config = net.load_saved_network(args.weights, args.device)
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    print(f"{args.weights.name}, widths {config['widths']}, {args.size} px, on {name}")
    print("| frames per call | median ms per call | p95 | median ms per frame |")
    print("|---|---|---|---|")
    rows = []
    for batch in (1, 2):  # one camera, both cameras in one call
        times = 1e3 * time_network(net, network, args.device, batch, args.size, args.iterations)
        median, p95 = float(np.median(times)), float(np.percentile(times, 95))
        print(f"| {batch} | {median:.2f} | {p95:.2f} | {median / batch:.2f} |")
        rows.append(dict(device=name, batch=batch, size=args.size, median_ms=median, p95_ms=p95))
    if args.results:
        args.results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
