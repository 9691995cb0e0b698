"""What storing demonstrations as AV1 video (`demos --video`) costs a policy trained on them.

Records the same episodes twice at the checkpoint's image size, as PNGs and as video (the
expert, the layouts and the action noise are seeded, so both hold the same frames), then
prints the images' mean absolute error and how far the checkpoint's predicted action chunks
move between the two versions of each frame, beside the actions' own size. A policy trained on
decoded video sees the first kind of image while it is evaluated on raw renders; a small
action difference says that shift is harmless to it.

    python benchmarks/studies/video_recording_error.py --episodes 1
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from knows_drake.policies.house_vla import load_house_policy

DIMENSIONS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def images_and_chunks(model, dataset) -> tuple[dict, np.ndarray]:
    """Every frame's images (uint8, as training sees them) and the model's action chunk for it
    (no image shift), from one decoding pass over `dataset`."""
    from knows_drake.policies.training import PreloadedFrames

    frames = PreloadedFrames(dataset, model, model.config.chunk, torch.device("cpu"))
    batch = frames.batch(torch.arange(len(frames)), torch.Generator().manual_seed(0), shift=0)
    with torch.no_grad():
        chunks = model(
            batch["observation.images.image"],
            batch["observation.images.wrist_image"],
            batch["words"],
            batch["observation.state"],
        ).numpy()
    return {"agent view": frames.images, "wrist": frames.wrist}, chunks


def run(*, checkpoint: str, episodes: int, task: int, out: Path) -> dict:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.demos import demo_tasks, record_demonstrations

    model = load_house_policy(None if checkpoint == "house" else checkpoint).model
    kwargs = dict(
        tasks=[demo_tasks()[task]], episodes=episodes, image_size=model.config.image_size,
        layouts="sampled", action_noise=0.2, keep_failures=True, progress=False,
    )  # fmt: skip
    decoded = {}
    for name, video in (("png", False), ("video", True)):
        record_demonstrations(out / name, video=video, **kwargs)
        dataset = LeRobotDataset("knows-drake/expert-demos", root=out / name)
        decoded[name] = images_and_chunks(model, dataset)
    (images_png, actions_png), (images_video, actions_video) = decoded["png"], decoded["video"]
    if len(actions_png) != len(actions_video):
        raise RuntimeError(
            f"the recordings differ: {len(actions_png)} vs {len(actions_video)} frames"
        )
    image_error = {
        camera: float((images_video[camera].float() - images_png[camera].float()).abs().mean())
        / 255
        for camera in images_png
    }
    return {
        "frames": len(actions_png),
        "image_error": image_error,
        "action_difference": np.abs(actions_png - actions_video).mean(axis=(0, 1)),
        "action_size": np.abs(actions_png).mean(axis=(0, 1)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="house", help="house (the shipped one) or a folder")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--task", type=int, default=0, help="index into demos.demo_tasks()")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        result = run(
            checkpoint=args.checkpoint, episodes=args.episodes, task=args.task, out=Path(folder)
        )
    print(f"{result['frames']} frames, each recorded as PNG and as AV1 video")
    print("| camera | mean abs image error (0..1) |\n|---|---|")
    for key, error in result["image_error"].items():
        print(f"| {key} | {error:.4f} |")
    print("| action | mean abs difference, PNG vs video input | mean abs action |\n|---|---|---|")
    rows = zip(DIMENSIONS, result["action_difference"], result["action_size"], strict=True)
    for name, diff, size in rows:
        print(f"| {name} | {diff:.4f} | {size:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
