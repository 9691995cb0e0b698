"""How far a house VLA checkpoint's action chunks are from the expert's labels on recorded
demonstrations: the training loss, broken down by action dimension and chunk step.

On demonstrations of layouts the checkpoint never saw it measures how well the model
generalises; on noisy (DART, `demos --action-noise`) recordings, how far the states a noisy arm
visits lie from what it learned. Each dataset gets a table of the mean absolute error at the
chunk's first step and over the whole chunk, beside the labels' own mean size.

    python benchmarks/studies/demo_chunk_error.py --data data/clean --data data/dart45v \\
        --episodes 0,1,2,3,4,5
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

from knows_drake.policies.house_vla import load_house_policy

DIMENSIONS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def run(*, checkpoint: str, data: list[Path], episodes: list[int] | None) -> list[dict]:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.training import PreloadedFrames, chunk_errors

    model = load_house_policy(None if checkpoint == "house" else checkpoint).model
    rows = []
    for root in data:
        if not (root / "meta").is_dir():
            raise SystemExit(f"error: {root} is not a LeRobotDataset (no meta/)")
        dataset = LeRobotDataset("knows-drake/expert-demos", root=root, episodes=episodes)
        frames = PreloadedFrames(dataset, model, model.config.chunk, torch.device("cpu"))
        errors = chunk_errors(model, frames)
        rows.append(
            {
                "checkpoint": checkpoint,
                "data": str(root),
                "episodes": dataset.num_episodes,
                "frames": len(frames),
                "l1": errors["l1"],
                "first_step": errors["per_offset"][0].tolist(),
                "whole_chunk": errors["per_offset"].mean(0).tolist(),
                "label_size": errors["label_size"].tolist(),
            }
        )
    return rows


def print_table(row: dict) -> None:
    print(
        f"\n{row['data']}: {row['episodes']} episodes, {row['frames']} frames, L1 {row['l1']:.4f}"
    )
    print("| | " + " | ".join(DIMENSIONS) + " |")
    print("|---" * (len(DIMENSIONS) + 1) + "|")
    for name in ("first_step", "whole_chunk", "label_size"):
        label = {"first_step": "error, step 0", "whole_chunk": "error, chunk mean"}.get(
            name, "mean |label|"
        )
        print(f"| {label} | " + " | ".join(f"{v:.3f}" for v in row[name]) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="house", help="a checkpoint folder, or house")
    parser.add_argument("--data", type=Path, action="append", required=True)
    parser.add_argument(
        "--episodes", default=None, help="comma-separated episode indices (default: all)"
    )
    parser.add_argument("--results", type=Path, default=None, help="append rows as JSONL")
    args = parser.parse_args()
    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    for row in run(checkpoint=args.checkpoint, data=args.data, episodes=episodes):
        print_table(row)
        if args.results:
            with args.results.open("a") as results:
                results.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
