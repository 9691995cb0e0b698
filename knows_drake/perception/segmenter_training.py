"""Trains the learned segmenter's network on rendered frames (simulator masks as labels).

Frames come from knows_drake.benchmark.segmentation_frames shards (`rgb`, `labels` indexing
the shard's object `names`, and their BDDL `categories` in `meta`); labels become network
classes through `segmenter_class`. A tenth of the layouts (by layout index) is held out to
report a validation mean IoU; evaluation layouts (LIBERO's init states) are never in the shards.

Training: random crops (`--crop`; 0: whole frames) with horizontal flips and colour jitter
(brightness, contrast, saturation, a small hue shift, pixel noise), class-weighted cross
entropy, AdamW with a one-cycle schedule. Lighting and texture changes are left out on purpose:
they measure robustness to what training never saw. A checkpoint (model, optimiser, step) is
written every `--checkpoint-every` steps and at the end; a re-run with the same `--run` resumes
from it. `--export` writes the weights and their provenance JSON (data, settings, time, device,
validation IoU), as LearnedSegmenter loads them.

    python -m knows_drake.perception.segmenter_training --data data/segmentation \\
        --run runs/segmenter --steps 3000 --crop 64 --batch 32 --export \\
        knows_drake/perception/weights/segmenter.pt
    python -m knows_drake.perception.segmenter_training --data data/segmentation \\
        --run runs/segmenter_gpu --device cuda --steps 20000 --crop 0 --batch 64 \\
        --widths 16,32,64,128 --export runs/segmenter_gpu/segmenter.pt
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from knows_drake.perception.learned import SEGMENTER_CLASSES, provenance_path, segmenter_class

logger = logging.getLogger(__name__)

VALIDATION_EVERY = 10  # layouts whose index is a multiple of this are held out


def class_table(categories) -> np.ndarray:
    """Shard label (+1: index 0 is 'no object') -> network class index."""
    table = np.zeros(len(categories) + 1, dtype=np.uint8)
    for index, category in enumerate(categories):
        visual = segmenter_class(category)
        table[index + 1] = 0 if visual is None else SEGMENTER_CLASSES.index(visual)
    return table


def load_frames(directories) -> dict:
    """Every shard under `directories`: rgb (N, H, W, 3) uint8, classes (N, H, W) uint8,
    validation (N,) bool, and the shard files read."""
    rgb, classes, validation, files = [], [], [], []
    for directory in directories:
        for path in sorted(Path(directory).glob("*.npz")):
            if path.name.endswith(".partial.npz"):
                continue
            with np.load(path) as data:
                meta = json.loads(str(data["meta"]))
                table = class_table(meta["categories"])
                rgb.append(data["rgb"])
                classes.append(table[data["labels"].astype(np.int64) + 1])
                validation.append(data["layout"] % VALIDATION_EVERY == 0)
            files.append(path)
    if not files:
        raise FileNotFoundError(f"no shards (*.npz) under {list(map(str, directories))}")
    return dict(
        rgb=np.concatenate(rgb),
        classes=np.concatenate(classes),
        validation=np.concatenate(validation),
        files=files,
    )


def data_fingerprint(files) -> str:
    digest = hashlib.sha256()
    for path in sorted(files, key=lambda p: p.name):
        digest.update(path.name.encode())
        digest.update(str(path.stat().st_size).encode())
    return digest.hexdigest()[:16]


def class_weights(classes: np.ndarray, cap: float = 10.0) -> np.ndarray:
    """Inverse square-root frequency, normalised to background 1, capped."""
    counts = np.bincount(classes.ravel(), minlength=len(SEGMENTER_CLASSES)).astype(float)
    frequency = counts / counts.sum()
    weights = np.where(counts > 0, np.sqrt(frequency[0] / np.maximum(frequency, 1e-12)), 1.0)
    return np.minimum(weights, cap)


def _batch(data, indices, crop: int, rng: np.random.Generator):
    """Crops (random; half of them centred on a pixel of an object class drawn uniformly from
    those in the frame, so that small and rare classes are seen as often) and flips."""
    rgb, classes = data["rgb"], data["classes"]
    height, width = rgb.shape[1:3]
    if not crop or crop >= min(height, width):
        images, labels = rgb[indices], classes[indices]
    else:
        images = np.empty((len(indices), crop, crop, 3), dtype=np.uint8)
        labels = np.empty((len(indices), crop, crop), dtype=np.uint8)
        for row, index in enumerate(indices):
            top, left = rng.integers(0, height - crop + 1), rng.integers(0, width - crop + 1)
            if rng.uniform() < 0.5:
                present = np.unique(classes[index])
                present = present[present > 0]
                v = u = ()
                if len(present):
                    v, u = np.nonzero(classes[index] == rng.choice(present))
                if len(v):
                    pick = rng.integers(len(v))
                    top = int(np.clip(v[pick] - crop // 2, 0, height - crop))
                    left = int(np.clip(u[pick] - crop // 2, 0, width - crop))
            images[row] = rgb[index, top : top + crop, left : left + crop]
            labels[row] = classes[index, top : top + crop, left : left + crop]
    flip = rng.uniform(size=len(indices)) < 0.5
    images[flip] = images[flip, :, ::-1]
    labels[flip] = labels[flip, :, ::-1]
    return images, labels


def colour_jitter(torch, images, generator):
    """(B, 3, H, W) in [0, 1]: brightness, contrast, saturation, hue shift, noise, per image."""
    batch = images.shape[0]

    def uniform(low, high):
        shape = (batch, 1, 1, 1)
        return low + (high - low) * torch.rand(shape, generator=generator, device=images.device)

    images = images * uniform(0.7, 1.3)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    images = (images - mean) * uniform(0.7, 1.3) + mean
    grey = images.mean(dim=1, keepdim=True)
    images = (images - grey) * uniform(0.6, 1.4) + grey
    # a small hue shift: rotate the chroma about the grey axis
    angle = uniform(-0.25, 0.25)
    cos, sin = torch.cos(angle), torch.sin(angle)
    grey = images.mean(dim=1, keepdim=True)
    chroma = images - grey
    axis = torch.tensor([1.0, 1.0, 1.0], device=images.device) / math.sqrt(3.0)
    cross = torch.cross(axis.view(1, 3, 1, 1).expand_as(chroma), chroma, dim=1)
    images = grey + chroma * cos + cross * sin
    noise = torch.randn(images.shape, generator=generator, device=images.device)
    images = images + noise * uniform(0.0, 0.02)
    return images.clamp(0.0, 1.0)


def mean_iou(predicted: np.ndarray, truth: np.ndarray) -> tuple[float, dict]:
    """Mean IoU over the object classes present in `truth` (background left out)."""
    ious = {}
    for index in np.unique(truth):
        if index == 0:
            continue
        p, t = predicted == index, truth == index
        ious[SEGMENTER_CLASSES[index]] = float((p & t).sum() / max((p | t).sum(), 1))
    return (float(np.mean(list(ious.values()))) if ious else float("nan")), ious


def evaluate(torch, network, data, indices, device, batch: int = 32) -> tuple[float, dict]:
    from knows_drake.perception.segmenter_net import rgb_to_tensor

    network.eval()
    predicted = []
    with torch.inference_mode():
        for start in range(0, len(indices), batch):
            chunk = indices[start : start + batch]
            logits = network(rgb_to_tensor(data["rgb"][chunk], device))
            predicted.append(logits.argmax(1).cpu().numpy().astype(np.uint8))
    network.train()
    if not predicted:
        return float("nan"), {}
    return mean_iou(np.concatenate(predicted), data["classes"][indices])


def train(args) -> dict:
    import torch
    import torch.nn.functional as F  # noqa: N812

    from knows_drake.perception.segmenter_net import SegmenterNet, parameter_count, rgb_to_tensor

    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    data = load_frames(args.data)
    train_indices = np.flatnonzero(~data["validation"])
    val_indices = np.flatnonzero(data["validation"])
    logger.info(
        "%d frames (%d training, %d validation) from %d shards",
        len(data["rgb"]), len(train_indices), len(val_indices), len(data["files"]),
    )  # fmt: skip
    widths = tuple(int(w) for w in args.widths.split(","))
    torch.manual_seed(args.seed)
    network = SegmenterNet(len(SEGMENTER_CLASSES), widths).to(device)
    optimiser = torch.optim.AdamW(network.parameters(), lr=args.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=args.lr, total_steps=args.steps, pct_start=0.1
    )
    weights = torch.tensor(class_weights(data["classes"][train_indices]), dtype=torch.float32)
    weights = weights.to(device)
    checkpoint_path = run / "checkpoint.pt"
    step, elapsed = 0, 0.0
    history = []
    if checkpoint_path.exists():
        saved = torch.load(checkpoint_path, map_location=device, weights_only=False)
        if saved.get("total_steps") != args.steps or tuple(saved["widths"]) != widths:
            raise ValueError(
                f"{checkpoint_path} is a run of {saved.get('total_steps')} steps with widths "
                f"{saved['widths']}: resume it with the same --steps and --widths, or start a "
                "new --run"
            )
        network.load_state_dict(saved["model"])
        optimiser.load_state_dict(saved["optimiser"])
        schedule.load_state_dict(saved["schedule"])
        step, elapsed, history = saved["step"], saved["elapsed"], saved["history"]
        logger.info("resumed at step %d", step)
    rng = np.random.default_rng([args.seed, step])
    generator = torch.Generator(device=device).manual_seed(args.seed + step)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.startswith("cuda") else None

    def save_checkpoint():
        partial = checkpoint_path.with_suffix(".partial")
        torch.save(
            dict(
                model=network.state_dict(), optimiser=optimiser.state_dict(),
                schedule=schedule.state_dict(), step=step, elapsed=elapsed, history=history,
                widths=widths, total_steps=args.steps,
            ),
            partial,
        )  # fmt: skip
        os.replace(partial, checkpoint_path)

    network.train()
    started = time.perf_counter() - elapsed
    deadline = started + 60.0 * args.minutes if args.minutes else math.inf
    running = []
    while step < args.steps and time.perf_counter() < deadline:
        indices = rng.choice(train_indices, args.batch)
        images, labels = _batch(data, indices, args.crop, rng)
        images = colour_jitter(torch, rgb_to_tensor(images, device), generator)
        labels = torch.as_tensor(labels.astype(np.int64), device=device)
        if autocast is not None:
            with autocast:
                logits = network(images)
        else:
            logits = network(images)
        loss = F.cross_entropy(logits.float(), labels, weight=weights)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        step += 1
        running.append(float(loss))
        if step % args.log_every == 0:
            logger.info(
                "step %d loss %.4f lr %.2e %.1f samples/s", step, np.mean(running),
                schedule.get_last_lr()[0],
                args.batch * step / max(time.perf_counter() - started, 1e-9),
            )  # fmt: skip
            history.append(dict(step=step, loss=float(np.mean(running))))
            running = []
        if step % args.checkpoint_every == 0:
            elapsed = time.perf_counter() - started
            save_checkpoint()
    elapsed = time.perf_counter() - started
    save_checkpoint()
    val_iou, per_class = evaluate(torch, network, data, val_indices, device)
    logger.info("validation mean IoU %.3f after %d steps, %.0f s", val_iou, step, elapsed)
    summary = dict(
        steps=step, elapsed_s=elapsed, validation_mean_iou=val_iou, validation_iou=per_class,
        frames=int(len(data["rgb"])), training_frames=int(len(train_indices)),
        validation_frames=int(len(val_indices)), parameters=parameter_count(network),
        widths=list(widths), crop=args.crop, batch=args.batch, lr=args.lr, seed=args.seed,
        device=device, threads=args.threads, loss_history=history[-20:],
        data_files=[p.name for p in data["files"]],
        data_fingerprint=data_fingerprint(data["files"]),
    )  # fmt: skip
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.export:
        export(torch, network, widths, Path(args.export), summary)
    return summary


def export(torch, network, widths, path: Path, summary: dict) -> None:
    """Weights (state dict + config) and the provenance JSON beside them."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    config = dict(classes=list(SEGMENTER_CLASSES), widths=list(widths), image_multiple=8)
    torch.save(dict(state_dict=state, config=config), path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    provenance = dict(
        weights=path.name,
        sha256=digest,
        bytes=path.stat().st_size,
        created=datetime.date.today().isoformat(),
        initialised="from scratch (torch default initialisation, seeded): no pretrained weights",
        architecture="knows_drake.perception.segmenter_net.SegmenterNet (U-Net, 4 stages)",
        classes=list(SEGMENTER_CLASSES),
        labels="the simulator's instance segmentation of the rendered frames",
        layouts="LIBERO placement sampler, env.seed from 200000 (segmentation_frames); "
        "disjoint from the evaluation's init states 0..49",
        training=summary,
    )
    provenance_path(path).write_text(json.dumps(provenance, indent=1) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, nargs="+", default=[Path("data/segmentation")])
    parser.add_argument("--run", type=Path, default=Path("runs/segmenter"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--minutes", type=float, default=0.0, help="stop early after this")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--crop", type=int, default=64, help="0: whole frames")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--widths", default="8,24,48,64")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's)")
    parser.add_argument("--log-every", type=int, default=50)
    parser.add_argument("--checkpoint-every", type=int, default=200)
    parser.add_argument("--export", type=Path, help="write the weights + provenance JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    summary = train(args)
    print(json.dumps({k: summary[k] for k in ("steps", "elapsed_s", "validation_mean_iou")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
