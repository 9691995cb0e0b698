"""Training the house VLA on demonstration LeRobotDatasets (the library behind
`python -m knows_drake.train`).

Seeded and resumable: `<out>/last.pt` holds the model, optimiser, step and random states and is
written every `--checkpoint-every` steps; a re-run with the same `--out` continues from it. At
the end the policy is exported to `<out>/policy` (safetensors + config, with the dataset's
fingerprint and this command) and the loss curve to `<out>/loss.png` (and `loss.csv`). The same
code runs on a GPU (`--device cuda`, bf16 autocast) and, slowly, on the CPU.

Every frame is decoded once (through lerobot's loader) into tensors on the training device, so
a step gathers its batch by index instead of decoding PNGs (50k frames at 128 px are about 5 GB
of uint8). Action chunks are cut from the episode's own actions and padded past its end as
lerobot's `delta_timestamps` does (padding masked out of the loss). Both images are shifted by up
to `--shift` pixels per sample (replicate padding), the usual remedy for behaviour cloning
from few demonstrations.

Several recordings (`--data A --data B`, e.g. clean and DART-noisy demonstrations) train as one
dataset: their frames are concatenated, episodes kept apart, the vocabulary is the union of their
instructions, and the exported metadata lists each recording's fingerprint.

Grounding co-training (`--grounding-fraction F`, recordings made with `--grounding`): each step
adds F x batch-size grounding samples to the action batch: frames drawn like the action ones,
each with one of its objects, chosen so that every role present in the frame (target,
destination, obstacle, distractor) is equally likely; the model locates the object named by the
query in both cameras (HouseVla.locate) and the loss adds `--grounding-weight` x [L1 on the
point and box where the object is in view + binary cross-entropy on being in view]. Where
several objects share the query's name (two black bowls), the nearest counts (the loss's
minimum over them). The image shift moves the labels with the pixels. loss.csv then also logs
the grounding loss and its point accuracy: the fraction of in-view points predicted within
POINT_TOLERANCE of the image width.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from knows_drake.policies.demos import fingerprint
from knows_drake.policies.grounding import (
    GROUNDING_KEY,
    MAX_OBJECTS,
    ROLES,
    recorded_grounding_objects,
    unflatten,
)

POINT_TOLERANCE = 0.1  # grounding accuracy: predicted point within this of the true one


@dataclass
class TrainConfig:
    data: Path | list[Path]  # one LeRobotDataset folder, or several trained on together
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
    wrist_grid: int = 8  # side of the wrist camera's token grid (the agent view's is 16)
    # The orientation features (house_vla.encode_state): "rotation_6d" is continuous where the
    # dataset's axis-angle flips sign (a gripper pointing down), "axis_angle" as recorded.
    state_encoding: str = "rotation_6d"
    shift: int = 4
    time_limit: float = 0.0  # seconds; > 0: save and stop (resumably) once exceeded
    # A trained checkpoint to start from (fine-tuning; house_vla.warm_start says what carries
    # over); "" trains from scratch. Ignored when resuming from <out>/last.pt.
    init_from: str = ""
    # Grounding co-training: grounding samples per step as a fraction of batch_size (0: off, and
    # the model has no grounding readout) and the weight of their loss beside the action loss.
    grounding_fraction: float = 0.0
    grounding_weight: float = 1.0

    @property
    def grounding(self) -> bool:
        return self.grounding_fraction > 0.0


def _seed_everything(seed: int) -> None:
    import torch  # lazy: torch takes seconds to import

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - the global RNG that data libraries draw from
    torch.manual_seed(seed)


def _roots(config: TrainConfig) -> list[Path]:
    roots = [config.data] if isinstance(config.data, (str, Path)) else list(config.data)
    if not roots:
        raise ValueError("no --data given")
    return [Path(root) for root in roots]


def _datasets(config: TrainConfig) -> list:
    """One LeRobotDataset per --data folder; refuses folders that are not one, and recordings
    whose images or state/action vectors differ in shape (they could not share a model)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # lazy: lerobot imports torch

    roots, datasets = _roots(config), []
    for root in roots:
        if not (root / "meta").is_dir():
            raise ValueError(f"{root} is not a LeRobotDataset (no meta/); record one first")
        datasets.append(LeRobotDataset("knows-drake/expert-demos", root=root))
    keys = ("observation.images.image", "observation.images.wrist_image", "observation.state")
    shapes = [
        tuple(tuple(d.meta.features[k]["shape"]) for k in (*keys, "action")) for d in datasets
    ]
    for root, shape in zip(roots[1:], shapes[1:], strict=True):
        if shape != shapes[0]:
            raise ValueError(
                f"{root} has other image/state/action shapes than {roots[0]}: "
                f"{shape} vs {shapes[0]}"
            )
    if config.grounding:
        for root, dataset in zip(roots, datasets, strict=True):
            if GROUNDING_KEY not in dataset.meta.features:
                raise ValueError(
                    f"{root} has no {GROUNDING_KEY}; record it with --grounding to train "
                    "grounding (or leave --grounding-fraction at 0)"
                )
    if not 0.0 <= config.grounding_fraction <= 4.0:
        raise ValueError(f"grounding_fraction must be in [0, 4], got {config.grounding_fraction}")
    return datasets


class PreloadedFrames:
    """Every frame of one or more demonstration datasets as tensors on one device, and batches
    of them: uint8 images, states, word ids, and H-step action chunks that stop at their
    episode's end (episodes of different datasets are numbered apart, so no chunk crosses).
    Given `grounding` (instruction -> GroundingObjects of every task in the datasets), also the
    frames' grounding labels and grounding batches (grounding_batch)."""

    def __init__(self, datasets, model, chunk: int, device, workers: int = 0, grounding=None):
        import torch  # lazy: torch takes seconds to import

        datasets = datasets if isinstance(datasets, (list, tuple)) else [datasets]
        names = ("image", "wrist", "state", "action", "episode", "words", "labels", "task")
        columns = {k: [] for k in names}
        tasks = sorted(grounding) if grounding else []
        first_episode = 0
        for dataset in datasets:
            loader = torch.utils.data.DataLoader(
                dataset, batch_size=256, shuffle=False, num_workers=workers
            )
            for batch in loader:
                to_uint8 = lambda x: (x * 255.0).round().to(torch.uint8)  # noqa: E731
                columns["image"].append(to_uint8(batch["observation.images.image"]))
                columns["wrist"].append(to_uint8(batch["observation.images.wrist_image"]))
                columns["state"].append(batch["observation.state"].float())
                columns["action"].append(batch["action"].float())
                columns["episode"].append(batch["episode_index"].long() + first_episode)
                columns["words"].append(model.tokenize(list(batch["task"])))
                if grounding:
                    columns["labels"].append(unflatten(batch[GROUNDING_KEY].float()))
                    columns["task"].append(
                        torch.tensor([_task_row(tasks, t) for t in batch["task"]])
                    )
            first_episode += dataset.num_episodes
        data = {k: torch.cat(v).to(device) for k, v in columns.items() if v}
        self.images, self.wrist = data["image"], data["wrist"]
        self.state, self.actions, self.words = data["state"], data["action"], data["words"]
        episode = data["episode"]
        if torch.any(episode[1:] < episode[:-1]):
            raise ValueError("dataset frames are not grouped by episode")
        # index of the last frame of each frame's episode
        change = torch.nonzero(episode[1:] != episode[:-1]).flatten()
        ends = torch.cat([change, torch.tensor([len(episode) - 1], device=device)])
        self.episode_end = ends[torch.searchsorted(ends, torch.arange(len(episode), device=device))]
        self.offsets = torch.arange(chunk, device=device)
        self.device = device
        self.grounding = bool(grounding)
        if grounding:
            self._index_grounding([grounding[t] for t in tasks], model, data, device)

    def _index_grounding(self, objects, model, data, device) -> None:
        """Per task (rows in sorted-instruction order): its objects' query word ids, which slots
        hold an object, their roles, and which objects share a name."""
        import torch  # lazy: torch takes seconds to import

        tasks, words = len(objects), model.config.max_words
        self.labels, self.task = data["labels"], data["task"]
        self.query_words = torch.zeros(tasks, MAX_OBJECTS, words, dtype=torch.long)
        self.present = torch.zeros(tasks, MAX_OBJECTS, dtype=torch.bool)
        self.role = torch.zeros(tasks, MAX_OBJECTS, dtype=torch.long)
        self.same_name = torch.zeros(tasks, MAX_OBJECTS, MAX_OBJECTS, dtype=torch.bool)
        for t, task in enumerate(objects):
            n = len(task.names)
            self.query_words[t, :n] = model.query_ids(list(task.queries))
            self.present[t, :n] = True
            self.role[t, :n] = torch.tensor([ROLES.index(r) for r in task.roles])
            for i, query in enumerate(task.queries):
                self.same_name[t, i, task.index(query)] = True
        for name in ("query_words", "present", "role", "same_name"):
            setattr(self, name, getattr(self, name).to(device))

    def __len__(self) -> int:
        return len(self.state)

    def batch(self, indices, generator, shift: int):
        import torch  # lazy: torch takes seconds to import

        steps = indices[:, None] + self.offsets[None]
        valid = steps <= self.episode_end[indices, None]
        steps = torch.minimum(steps, self.episode_end[indices, None])
        return {
            "observation.images.image": _shifted(self.images[indices], shift, generator),
            "observation.images.wrist_image": _shifted(self.wrist[indices], shift, generator),
            "observation.state": self.state[indices],
            "words": self.words[indices],
            "action": self.actions[steps],
            "action_is_pad": ~valid,
        }

    def grounding_batch(self, indices, generator, shift: int):
        """Grounding samples of frames `indices`: one object each, drawn so that each role
        present in the frame is equally likely, its query's word ids, and the labels (B,
        MAX_OBJECTS, cameras, fields) of the frame's objects moved with the image shift, with
        "candidates" (B, MAX_OBJECTS), the objects the query names."""
        # lazy: torch takes seconds to import
        import torch
        from torch.nn import functional

        if not self.grounding:
            raise ValueError("these frames were loaded without grounding labels")
        task = self.task[indices]
        present, role = self.present[task], self.role[task]
        one_hot = functional.one_hot(role, len(ROLES)).float() * present[..., None]  # (B, M, R)
        per_role = one_hot.sum(1, keepdim=True)  # (B, 1, roles): objects of each role
        weights = (one_hot / per_role.clamp(min=1)).sum(-1)  # each present role sums to 1
        chosen = torch.multinomial(weights, 1, generator=generator)[:, 0]
        agentview, agentview_moved = _shifted(self.images[indices], shift, generator, True)
        wrist, wrist_moved = _shifted(self.wrist[indices], shift, generator, True)
        labels = self.labels[indices].clone()
        for camera, (moved, size) in enumerate(
            ((agentview_moved, self.images.shape[-1]), (wrist_moved, self.wrist.shape[-1]))
        ):
            delta = (moved.to(labels.dtype) / size)[:, None, :]  # (B, 1, [dx, dy])
            label = labels[:, :, camera]
            label[..., 0:2] += delta
            label[..., 2:6] = (label[..., 2:6] + delta.repeat(1, 1, 2)).clamp(0.0, 1.0)
            inside = ((label[..., 0:2] >= 0.0) & (label[..., 0:2] <= 1.0)).all(-1)
            label[..., 6] *= inside.to(label.dtype)
        rows = torch.arange(len(indices), device=indices.device)
        return {
            "observation.images.image": agentview,
            "observation.images.wrist_image": wrist,
            "observation.state": self.state[indices],
            "words": self.query_words[task, chosen],
            "labels": labels,
            "candidates": self.same_name[task, chosen] & present,
            "role": role[rows, chosen],
        }


def _task_row(tasks: list[str], task: str) -> int:
    if task not in tasks:
        raise ValueError(f"no grounding objects were recorded for the task {task!r}")
    return tasks.index(task)


def _shifted(images, shift: int, generator, offsets: bool = False):
    """uint8 (B, 3, H, W) -> float [0, 1], each image translated by up to `shift` px; with
    `offsets`, also how far each image's content moved, (B, [right, down]) pixels."""
    # lazy: torch takes seconds to import
    import torch
    from torch.nn import functional

    images = images.float() / 255.0
    if shift <= 0:
        still = torch.zeros(len(images), 2, device=images.device)
        return (images, still) if offsets else images
    b, _, h, w = images.shape
    padded = functional.pad(images, (shift,) * 4, mode="replicate")
    dy, dx = torch.randint(0, 2 * shift + 1, (2, b), generator=generator, device=images.device)
    rows = (torch.arange(h, device=images.device)[None] + dy[:, None])[:, :, None]
    cols = (torch.arange(w, device=images.device)[None] + dx[:, None])[:, None, :]
    batch = torch.arange(b, device=images.device)[:, None, None]
    shifted = padded.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)
    if offsets:  # output pixel (r, c) shows input (r + dy - shift, c + dx - shift)
        return shifted, torch.stack([shift - dx, shift - dy], -1).float()
    return shifted


def _model_config(config: TrainConfig, datasets, grounding=None):
    # lazy: house_vla imports torch
    from knows_drake.policies.house_vla import HouseVlaConfig, build_vocabulary

    # the grounding queries' words follow the instructions' in the vocabulary
    queries = [q for objects in (grounding or {}).values() for q in objects.queries]

    size = datasets[0].meta.features["observation.images.image"]["shape"][0]
    if config.wrist_grid < 1 or size % config.wrist_grid:
        raise ValueError(f"wrist_grid {config.wrist_grid} does not divide the {size} px images")
    return HouseVlaConfig.for_image_size(
        size,
        wrist_patch=size // config.wrist_grid,
        width=config.width,
        layers=config.layers,
        heads=config.heads,
        kv_heads=config.kv_heads,
        chunk=config.chunk,
        state_encoding=config.state_encoding,
        vocabulary=build_vocabulary([t for d in datasets for t in d.meta.tasks.index] + queries),
        grounding=config.grounding,
    )


def _grounding_objects(config: TrainConfig) -> dict:
    """instruction -> GroundingObjects over all recordings ({} without grounding)."""
    if not config.grounding:
        return {}
    merged = {}
    for root in _roots(config):
        for task, objects in recorded_grounding_objects(root).items():
            if merged.setdefault(task, objects) != objects:
                raise ValueError(f"recordings disagree on the objects of {task!r}")
    return merged


def _loss(model, batch):
    import torch  # lazy: torch takes seconds to import

    predicted = model(
        batch["observation.images.image"],
        batch["observation.images.wrist_image"],
        batch["words"],
        batch["observation.state"],
    )
    target = batch["action"]
    valid = (~batch["action_is_pad"]).float()[..., None]
    error = torch.abs(predicted.float() - target) * valid
    return error.sum() / (valid.sum() * target.shape[-1]).clamp(min=1.0)


def _grounding_terms(model, batch):
    """(loss per sample (B,), point hits (B, cameras), in view (B, cameras), bool) of a
    grounding batch, each against the nearest object the query names."""
    import torch  # lazy: torch takes seconds to import
    from torch.nn import functional

    predicted = model.locate(
        batch["observation.images.image"],
        batch["observation.images.wrist_image"],
        batch["words"],
        batch["observation.state"],
    ).float()[:, None]  # (B, 1, cameras, 7) against labels (B, M, cameras, 7)
    labels = batch["labels"]
    in_view = labels[..., 6]
    where = torch.abs(predicted[..., :6] - labels[..., :6]).mean(-1) * in_view
    seen = functional.binary_cross_entropy_with_logits(
        predicted[..., 6].expand_as(in_view), in_view, reduction="none"
    )
    per_object = (where + seen).sum(-1)  # (B, M): both cameras
    per_object = per_object.masked_fill(~batch["candidates"], float("inf"))
    loss, nearest = per_object.min(1)
    rows = torch.arange(len(nearest), device=nearest.device)
    label = labels[rows, nearest]  # (B, cameras, 7)
    error = torch.linalg.vector_norm(predicted[:, 0, :, :2] - label[..., :2], dim=-1)
    visible = label[..., 6] > 0.5
    return loss, (error <= POINT_TOLERANCE) & visible, visible


def _grounding_loss(model, batch):
    """(mean loss, point accuracy over in-view (sample, camera) pairs) of a grounding batch."""
    loss, hits, visible = _grounding_terms(model, batch)
    return loss.mean(), hits.sum() / visible.sum().clamp(min=1)


def grounding_accuracy(model, frames: PreloadedFrames, batch_size: int = 256) -> dict:
    """How well `model` locates every object of every frame in `frames` (no shift, eval mode):
    point accuracy (within POINT_TOLERANCE of the image width, over in-view pairs) overall,
    per camera and per role, the in-view classification accuracy, and the mean loss."""
    import torch  # lazy: torch takes seconds to import

    model.eval()
    hits = torch.zeros(len(ROLES), 2)
    seen = torch.zeros(len(ROLES), 2)
    view_right = view_count = loss_sum = 0.0
    generator = torch.Generator(device=frames.device).manual_seed(0)  # unused at shift 0
    with torch.no_grad():
        for obj in range(MAX_OBJECTS):
            for start in range(0, len(frames), batch_size):
                indices = torch.arange(
                    start, min(start + batch_size, len(frames)), device=frames.device
                )
                indices = indices[frames.present[frames.task[indices], obj]]
                if not len(indices):
                    continue
                batch = frames.grounding_batch(indices, generator, shift=0)
                task = frames.task[indices]
                batch["words"] = frames.query_words[task, obj]
                batch["candidates"] = frames.same_name[task, obj]
                batch["role"] = frames.role[task, obj]
                loss, hit, visible = _grounding_terms(model, batch)
                loss_sum += float(loss.sum())
                role = torch.nn.functional.one_hot(batch["role"], len(ROLES)).float().cpu()
                hits += role.T @ hit.float().cpu()
                seen += role.T @ visible.float().cpu()
                logits = model.locate(
                    batch["observation.images.image"],
                    batch["observation.images.wrist_image"],
                    batch["words"],
                    batch["observation.state"],
                )[..., 6]
                truth = batch["labels"][torch.arange(len(indices)), obj, :, 6] > 0.5
                view_right += float(((logits > 0) == truth).sum())
                view_count += truth.numel()
    ratio = lambda a, b: float(a / b) if b > 0 else None  # noqa: E731
    cameras = ("agentview", "wrist")
    return {
        "point_accuracy": ratio(hits.sum(), seen.sum()),
        "per_camera": {c: ratio(hits[:, i].sum(), seen[:, i].sum()) for i, c in enumerate(cameras)},
        "per_role": {
            r: ratio(hits[i].sum(), seen[i].sum()) for i, r in enumerate(ROLES) if seen[i].sum()
        },
        "in_view_accuracy": ratio(view_right, view_count),
        "loss": ratio(loss_sum, view_count / 2),
        "samples": int(view_count / 2),
    }


def chunk_errors(model, frames: PreloadedFrames, batch_size: int = 256) -> dict:
    """How far `model`'s action chunks are from the labels of every frame in `frames` (no image
    shift, eval mode): "per_offset" (H, 7) mean absolute error at each chunk step and action
    dimension, "label_size" (7,) the labels' mean magnitude, and "l1" the training loss's
    average over all of them (padding after an episode's end left out, as in training)."""
    import torch  # lazy: torch takes seconds to import

    model.eval()
    error = torch.zeros(model.config.chunk, 7, dtype=torch.float64)
    count = torch.zeros(model.config.chunk, 1, dtype=torch.float64)
    generator = torch.Generator(device=frames.device).manual_seed(0)  # unused at shift 0
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            indices = torch.arange(
                start, min(start + batch_size, len(frames)), device=frames.device
            )
            batch = frames.batch(indices, generator, shift=0)
            predicted = model(
                batch["observation.images.image"],
                batch["observation.images.wrist_image"],
                batch["words"],
                batch["observation.state"],
            )
            valid = (~batch["action_is_pad"]).double()[..., None]
            error += (torch.abs(predicted.double() - batch["action"].double()) * valid).sum(0).cpu()
            count += valid.sum(0).cpu()
    return {
        "per_offset": (error / count.clamp(min=1.0)).numpy(),
        "label_size": frames.actions.abs().double().mean(0).cpu().numpy(),
        "l1": float(error.sum() / (count.sum() * 7).clamp(min=1.0)),
    }


def train(
    config: TrainConfig, *, command: str = "", progress: bool = True, stop_at: int | None = None
) -> dict:
    """Trains (or continues) and exports the policy; returns a summary. Stopping at step
    `stop_at` saves `last.pt` and exports nothing; running out of `config.time_limit` saves and
    exports the policy as it is (its metadata records the step reached and the steps planned).
    Either way, the same command again continues."""
    # lazy: torch takes seconds to import, and house_vla imports it
    import torch

    from knows_drake.policies.house_vla import CONFIG, HouseVla, save_checkpoint, warm_start

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    datasets = _datasets(config)
    grounding = _grounding_objects(config)
    model_config = _model_config(config, datasets, grounding)
    _seed_everything(config.seed)
    device = torch.device(config.device)
    model = HouseVla(model_config)
    last = out / "last.pt"
    if config.init_from and not last.exists():
        adapted = warm_start(model, config.init_from)
        print(f"warm start from {config.init_from}; adapted: {adapted or 'none'}", file=sys.stderr)
    model = model.to(device).train()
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
    grounding_log = []  # per step: [grounding loss, point accuracy]
    roles_drawn = [0] * len(ROLES)  # how often each role was queried
    if last.exists():
        saved = torch.load(last, map_location=device, weights_only=False)
        if saved["model_config"] != dataclasses.asdict(model_config):
            raise ValueError(f"{last} was trained with another model config; use a new --out")
        model.load_state_dict(saved["model"])
        optimiser.load_state_dict(saved["optimiser"])
        scheduler.load_state_dict(saved["scheduler"])
        step, losses = saved["step"], saved["losses"]
        grounding_log = saved.get("grounding_log", [])
        roles_drawn = saved.get("roles_drawn", roles_drawn)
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
                "grounding_log": grounding_log,
                "roles_drawn": roles_drawn,
                "model_config": dataclasses.asdict(model_config),
                "python_rng": random.getstate(),
                "numpy_rng": np.random.get_state(),  # noqa: NPY002
                "torch_rng": torch.get_rng_state(),
            },
            last.with_suffix(".tmp"),
        )
        last.with_suffix(".tmp").replace(last)  # atomic: a killed run keeps the previous one

    frames = PreloadedFrames(
        datasets, model, config.chunk, device, workers=config.workers, grounding=grounding
    )
    grounding_size = round(config.grounding_fraction * config.batch_size)
    if config.grounding and grounding_size < 1:
        raise ValueError("grounding_fraction x batch_size must give at least one sample")
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")
    bar = tqdm(total=config.steps, initial=step, unit="step", disable=not progress)
    started = time.perf_counter()
    pending = []  # this step's losses, still on the device: one sync per log interval
    pending_grounding, pending_roles = [], []

    def flush():
        if pending:
            losses.extend(torch.stack(pending).float().cpu().tolist())
            pending.clear()
        if pending_grounding:
            grounding_log.extend(torch.stack(pending_grounding).float().cpu().tolist())
            pending_grounding.clear()
            for role in torch.cat(pending_roles).cpu().tolist():
                roles_drawn[role] += 1
            pending_roles.clear()

    while step < config.steps:
        # One generator per step, seeded by (seed, step): a resumed run draws the same batches.
        generator = torch.Generator(device=device).manual_seed(config.seed * 1_000_003 + step)
        indices = torch.randint(
            0, len(frames), (config.batch_size,), generator=generator, device=device
        )
        with autocast:
            loss = _loss(model, frames.batch(indices, generator, config.shift))
            total = loss
            if config.grounding:
                grounded = torch.randint(
                    0, len(frames), (grounding_size,), generator=generator, device=device
                )
                batch = frames.grounding_batch(grounded, generator, config.shift)
                grounding_loss, accuracy = _grounding_loss(model, batch)
                total = loss + config.grounding_weight * grounding_loss
                pending_grounding.append(torch.stack([grounding_loss.detach(), accuracy]))
                pending_roles.append(batch["role"])
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        scheduler.step()
        step += 1
        pending.append(loss.detach())
        if step % config.log_every == 0:
            flush()
            postfix = {"loss": f"{np.mean(losses[-config.log_every :]):.4f}"}
            if grounding_log:
                recent = np.mean(grounding_log[-config.log_every :], axis=0)
                postfix |= {"grounding": f"{recent[0]:.4f}", "accuracy": f"{recent[1]:.2f}"}
            bar.set_postfix(postfix)
        bar.update()
        if step % config.checkpoint_every == 0 or step == config.steps:
            flush()
            save()
        if step < config.steps and step == stop_at:
            bar.close()
            flush()
            save()
            _write_loss_curve(out, losses, grounding_log)
            return {"steps": step, "stopped_early": True, "seconds": time.perf_counter() - started}
        if config.time_limit > 0 and time.perf_counter() - started > config.time_limit:
            break  # out of time: save and export what there is (metadata says how far it got)
    bar.close()
    flush()
    save()
    provenance = {}
    if config.init_from:  # a fine-tune: keep the chain back to the first dataset
        parent = json.loads((Path(config.init_from) / CONFIG).read_text())
        provenance = {"init_from": config.init_from, "parent": parent.get("metadata", {})}
    roots = _roots(config)
    prints = [fingerprint(root) for root in roots]
    if len(roots) > 1:  # one fingerprint for the whole, and each recording's own
        provenance["datasets"] = [
            {"root": str(r), "fingerprint": f, "episodes": d.num_episodes, "frames": d.num_frames}
            for r, f, d in zip(roots, prints, datasets, strict=True)
        ]
    export = save_checkpoint(
        model.eval().cpu(),
        out / "policy",
        dataset_fingerprint=prints[0] if len(roots) == 1 else _combined(prints),
        dataset_episodes=sum(d.num_episodes for d in datasets),
        dataset_frames=sum(d.num_frames for d in datasets),
        command=command,
        steps=step,
        planned_steps=config.steps,
        **provenance,
        **(
            {"grounding_objects": {t: o.to_json() for t, o in grounding.items()}}
            if grounding
            else {}
        ),
    )
    _write_loss_curve(out, losses, grounding_log)
    summary = {
        "steps": step,
        "first_loss": losses[0] if losses else None,
        "final_loss": float(np.mean(losses[-min(len(losses), config.log_every) :])),
        "seconds": time.perf_counter() - started,
        "policy": str(export),
    }
    if grounding_log:
        recent = np.mean(grounding_log[-min(len(grounding_log), config.log_every) :], axis=0)
        summary |= {
            "first_grounding_loss": grounding_log[0][0],
            "final_grounding_loss": float(recent[0]),
            "final_grounding_accuracy": float(recent[1]),
            "grounding_roles_drawn": dict(zip(ROLES, roles_drawn, strict=True)),
        }
    return summary


def _combined(fingerprints: list[str]) -> str:
    return hashlib.sha256("".join(fingerprints).encode()).hexdigest()


def _write_loss_curve(out: Path, losses: list[float], grounding_log=()) -> None:
    """loss.csv (step, action loss[, grounding loss, grounding point accuracy]) and loss.png."""
    if grounding_log:
        pairs = zip(losses, grounding_log, strict=True)
        rows = [f"{i + 1},{v},{g},{a}\n" for i, (v, (g, a)) in enumerate(pairs)]
        header = "step,loss,grounding_loss,grounding_accuracy\n"
    else:
        rows, header = [f"{i + 1},{v}\n" for i, v in enumerate(losses)], "step,loss\n"
    (out / "loss.csv").write_text(header + "".join(rows))
    try:  # lazy: matplotlib is optional (dev extra) and ~1 s to import
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the CSV is always there
        return
    figure, axes = plt.subplots(figsize=(6, 3.5))
    window = max(1, len(losses) // 100)
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    axes.plot(np.arange(len(smooth)) + window, smooth, label="action L1")
    if len(grounding_log):
        grounding = np.convolve(np.asarray(grounding_log)[:, 0], np.ones(window) / window, "valid")
        axes.plot(np.arange(len(grounding)) + window, grounding, label="grounding")
        axes.legend()
    axes.set(xlabel="step", ylabel="L1 action loss", yscale="log", title="house VLA training")
    figure.tight_layout()
    figure.savefig(out / "loss.png", dpi=120)
    plt.close(figure)
