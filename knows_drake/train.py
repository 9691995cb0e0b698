"""python -m knows_drake.train: train the house VLA on a demonstration LeRobotDataset.

Seeded and resumable: `<out>/last.pt` holds the model, optimiser, step and random states and is
written every `--checkpoint-every` steps; a re-run with the same `--out` continues from it. At
the end the policy is exported to `<out>/policy` (safetensors + config, with the dataset's
fingerprint and this command) and the loss curve to `<out>/loss.png` (and `loss.csv`). The same
code runs on a GPU (`--device cuda`) and, slowly, on the CPU.

    python -m knows_drake.train --data data/demos --out runs/house_vla --steps 20000
    python -m knows_drake.train --data data/demos --out runs/tiny --steps 200 --width 64
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class TrainConfig:
    data: Path
    out: Path
    steps: int = 20000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 500
    seed: int = 0
    device: str = "cpu"
    workers: int = 2
    checkpoint_every: int = 1000
    log_every: int = 50
    width: int = 128
    layers: int = 4
    heads: int = 4
    kv_heads: int = 1
    chunk: int = 8


def _seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - the global RNG that data libraries draw from
    torch.manual_seed(seed)


def _dataset(config: TrainConfig):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(config.data)
    if not (root / "meta").is_dir():
        raise ValueError(f"{root} is not a LeRobotDataset (no meta/); record one first")
    info = json.loads((root / "meta" / "info.json").read_text())
    fps = info["fps"]
    return LeRobotDataset(
        "knows-drake/expert-demos",
        root=root,
        delta_timestamps={"action": [i / fps for i in range(config.chunk)]},
    )


def _model_config(config: TrainConfig, dataset):
    from knows_drake.policies.house_vla import HouseVlaConfig, build_vocabulary

    size = dataset.meta.features["observation.images.image"]["shape"][0]
    return HouseVlaConfig.for_image_size(
        size,
        width=config.width,
        layers=config.layers,
        heads=config.heads,
        kv_heads=config.kv_heads,
        chunk=config.chunk,
        vocabulary=build_vocabulary(list(dataset.meta.tasks.index)),
    )


def _loss(model, batch, device):
    import torch

    agentview = batch["observation.images.image"].to(device)
    wrist = batch["observation.images.wrist_image"].to(device)
    words = model.tokenize(list(batch["task"])).to(device)
    state = batch["observation.state"].to(device)
    target = batch["action"].to(device)
    valid = (~batch["action_is_pad"].to(device)).float()[..., None]
    error = torch.abs(model(agentview, wrist, words, state) - target) * valid
    return error.sum() / (valid.sum() * target.shape[-1]).clamp(min=1.0)


def train(config: TrainConfig, *, command: str = "", progress: bool = True) -> dict:
    """Trains (or continues) and exports the policy; returns a summary."""
    import torch
    from tqdm import tqdm

    from knows_drake.policies.demos import fingerprint
    from knows_drake.policies.house_vla import HouseVla, save_checkpoint

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = _dataset(config)
    model_config = _model_config(config, dataset)
    _seed_everything(config.seed)
    device = torch.device(config.device)
    model = HouseVla(model_config).to(device).train()
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.lr, weight_decay=config.weight_decay
    )

    def lr_at(step):  # linear warm-up, then cosine to 10 %
        if step < config.warmup:
            return (step + 1) / config.warmup
        progress_ = (step - config.warmup) / max(1, config.steps - config.warmup)
        return 0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(progress_, 1.0)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, lr_at)
    step, losses = 0, []
    last = out / "last.pt"
    if last.exists():
        saved = torch.load(last, map_location=device, weights_only=False)
        if saved["model_config"] != dataclasses.asdict(model_config):
            raise ValueError(f"{last} was trained with another model config; use a new --out")
        model.load_state_dict(saved["model"])
        optimiser.load_state_dict(saved["optimiser"])
        scheduler.load_state_dict(saved["scheduler"])
        step, losses = saved["step"], saved["losses"]
        random.setstate(saved["python_rng"])
        np.random.set_state(saved["numpy_rng"])  # noqa: NPY002 - see _seed_everything
        torch.set_rng_state(saved["torch_rng"])

    def save():
        torch.save(
            {
                "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "scheduler": scheduler.state_dict(),
                "step": step,
                "losses": losses,
                "model_config": dataclasses.asdict(model_config),
                "python_rng": random.getstate(),
                "numpy_rng": np.random.get_state(),  # noqa: NPY002
                "torch_rng": torch.get_rng_state(),
            },
            last.with_suffix(".tmp"),
        )
        last.with_suffix(".tmp").replace(last)  # atomic: a killed run keeps the previous one

    generator = torch.Generator().manual_seed(config.seed + step)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=config.batch_size,
        shuffle=True,
        num_workers=config.workers,
        drop_last=len(dataset) >= config.batch_size,
        generator=generator,
        persistent_workers=config.workers > 0,
    )
    bar = tqdm(total=config.steps, initial=step, unit="step", disable=not progress)
    started = time.perf_counter()
    while step < config.steps:
        for batch in loader:
            loss = _loss(model, batch, device)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimiser.step()
            scheduler.step()
            step += 1
            losses.append(loss.item())
            if step % config.log_every == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-config.log_every :]):.4f}")
            bar.update()
            if step % config.checkpoint_every == 0 or step == config.steps:
                save()
            if step >= config.steps:
                break
    bar.close()
    save()
    export = save_checkpoint(
        model.eval().cpu(),
        out / "policy",
        dataset_fingerprint=fingerprint(config.data),
        dataset_episodes=dataset.num_episodes,
        dataset_frames=dataset.num_frames,
        command=command,
        steps=step,
    )
    _write_loss_curve(out, losses)
    return {
        "steps": step,
        "first_loss": losses[0] if losses else None,
        "final_loss": float(np.mean(losses[-min(len(losses), config.log_every) :])),
        "seconds": time.perf_counter() - started,
        "policy": str(export),
    }


def _write_loss_curve(out: Path, losses: list[float]) -> None:
    (out / "loss.csv").write_text(
        "step,loss\n" + "".join(f"{i + 1},{v}\n" for i, v in enumerate(losses))
    )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the CSV is always there
        return
    figure, axes = plt.subplots(figsize=(6, 3.5))
    window = max(1, len(losses) // 100)
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    axes.plot(np.arange(len(smooth)) + window, smooth)
    axes.set(xlabel="step", ylabel="L1 action loss", yscale="log", title="house VLA training")
    figure.tight_layout()
    figure.savefig(out / "loss.png", dpi=120)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    defaults = TrainConfig(data=Path(), out=Path())
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name in ("data", "out"):
            parser.add_argument(flag, type=Path, required=True)
        else:
            parser.add_argument(
                flag, type=type(getattr(defaults, f.name)), default=getattr(defaults, f.name)
            )
    args = parser.parse_args(argv)
    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    command = "python -m knows_drake.train " + " ".join(
        shlex.quote(a) for a in (argv or sys.argv[1:])
    )
    try:
        summary = train(config, command=command)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
