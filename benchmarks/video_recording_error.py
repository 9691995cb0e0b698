"""What storing demonstrations as AV1 video (`demos --video`) costs a policy trained on them.

Records the same episodes twice, as PNGs and as video (the expert, the layouts and the action
noise are seeded, so both hold the same frames), then prints the images' mean absolute error
and how far a checkpoint's predicted action chunks move between the two versions of each
frame, beside the actions' own size. A policy trained on decoded video sees the first kind of
image while it is evaluated on raw renders; a small action difference says that shift is
harmless to it.

    python benchmarks/video_recording_error.py --episodes 1 --image-size 128
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT, load_checkpoint

DIMENSIONS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def predicted_chunks(model, dataset):
    """The model's action chunk for every frame of `dataset` (no image shift)."""
    from knows_drake.train import PreloadedFrames

    frames = PreloadedFrames(dataset, model, model.config.chunk, torch.device("cpu"))
    batch = frames.batch(torch.arange(len(frames)), torch.Generator().manual_seed(0), shift=0)
    with torch.no_grad():
        return model(
            batch["observation.images.image"],
            batch["observation.images.wrist_image"],
            batch["words"],
            batch["observation.state"],
        ).numpy()


def run(*, checkpoint: str, episodes: int, image_size: int, task: int, out: Path) -> dict:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.demos import demo_tasks, record_demonstrations

    model, _ = load_checkpoint(SHIPPED_CHECKPOINT if checkpoint == "house" else checkpoint)
    if model.config.image_size != image_size:
        raise ValueError(
            f"{checkpoint} reads {model.config.image_size} px images, not {image_size}"
        )
    kwargs = dict(
        tasks=[demo_tasks()[task]], episodes=episodes, image_size=image_size, layouts="sampled",
        action_noise=0.2, keep_failures=True, progress=False,
    )  # fmt: skip
    datasets = {}
    for name, video in (("png", False), ("video", True)):
        record_demonstrations(out / name, video=video, **kwargs)
        datasets[name] = LeRobotDataset("knows-drake/expert-demos", root=out / name)
    png, video = datasets["png"], datasets["video"]
    if png.num_frames != video.num_frames:
        raise RuntimeError(f"the recordings differ: {png.num_frames} vs {video.num_frames} frames")
    image_error = {
        key: float(np.mean([(video[i][key] - png[i][key]).abs().mean() for i in range(len(png))]))
        for key in video.meta.video_keys
    }
    actions_png, actions_video = predicted_chunks(model, png), predicted_chunks(model, video)
    return {
        "frames": png.num_frames,
        "image_error": image_error,
        "action_difference": np.abs(actions_png - actions_video).mean(axis=(0, 1)),
        "action_size": np.abs(actions_png).mean(axis=(0, 1)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default="house", help="house (the shipped one) or a folder")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--task", type=int, default=0, help="index into demos.demo_tasks()")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        result = run(
            checkpoint=args.checkpoint, episodes=args.episodes, image_size=args.image_size,
            task=args.task, out=Path(folder),
        )  # fmt: skip
    print(f"{result['frames']} frames, each recorded as PNG and as AV1 video")
    print("| image | mean abs error (0..1) |\n|---|---|")
    for key, error in result["image_error"].items():
        print(f"| {key} | {error:.4f} |")
    print("| action | mean abs difference, PNG vs video input | mean abs action |\n|---|---|---|")
    rows = zip(DIMENSIONS, result["action_difference"], result["action_size"], strict=True)
    for name, diff, size in rows:
        print(f"| {name} | {diff:.4f} | {size:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
