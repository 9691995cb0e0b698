"""What grounding co-training does to a house VLA, measured offline on recorded demonstrations
with grounding labels (`demos --grounding`): how well the model locates named objects (for a
model with the grounding readout), and how much of each attention unit's agent-view mass falls
on the target while the expert reaches for it, the quantity KNOWS relies on.

Attention: for every frame before the expert first closes the gripper (reaching), the action
queries' agent-view grid of every (layer, head) (attention.extraction.all_grids) is summed
over the grid cells whose centres lie in the target's projected box (the task's first target).
Chance is the box's share of the grid: a unit that spreads its attention evenly gets that much.
Reported per checkpoint: the best unit's mean mass, the mean over units, and chance; and the
action chunks' L1 error against the expert's labels (training.chunk_errors), to see what the
grounding objective costs the actions.

    python benchmarks/studies/grounding_attention.py --data data/grounded_heldout \\
        --checkpoint runs/grounded/policy --checkpoint runs/plain/policy
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

from knows_drake.policies.grounding import GROUNDING_KEY, recorded_grounding_objects, unflatten


def target_attention(policy, dataset, objects) -> dict:
    """Mean agent-view attention mass on the target's box while reaching, per (layer, head)."""
    from knows_drake.attention.extraction import all_grids
    from knows_drake.policies.interface import Observation

    model = policy.model
    grid = model.config.grid("agentview")
    centres = (np.arange(grid) + 0.5) / grid
    masses, chance = [], []
    reaching = None
    for index in range(len(dataset)):
        frame = dataset[index]
        if reaching is None or int(frame["frame_index"]) == 0:
            reaching = True  # a new episode starts reaching
        reaching = reaching and float(frame["action"][6]) <= 0.0  # until the gripper closes
        if not reaching:
            continue
        task = objects[frame["task"]]
        target = task.roles.index("target")
        u_min, v_min, u_max, v_max, in_view = unflatten(frame[GROUNDING_KEY].numpy())[target, 0, 2:]
        if not in_view:
            continue
        inside = np.outer(
            (centres >= v_min) & (centres <= v_max), (centres >= u_min) & (centres <= u_max)
        ).astype(float)
        to_uint8 = lambda x: (x.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)  # noqa: E731
        observation = Observation(
            agentview_rgb=to_uint8(frame["observation.images.image"]),
            wrist_rgb=to_uint8(frame["observation.images.wrist_image"]),
            state=frame["observation.state"].numpy(),
            instruction=frame["task"],
        )
        grids = all_grids(model, policy.infer(observation), frame["task"])
        masses.append(np.einsum("lhij,ij->lh", grids, inside))
        chance.append(inside.mean())
    mean = np.mean(masses, 0)
    layer, head = np.unravel_index(int(mean.argmax()), mean.shape)
    return {
        "frames": len(masses),
        "best_unit": [int(layer), int(head)],
        "best_mass": float(mean.max()),
        "mean_mass": float(mean.mean()),
        "chance": float(np.mean(chance)),
        "per_unit": np.round(mean, 4).tolist(),
    }


def run(*, checkpoints: list[str], data: Path) -> list[dict]:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from knows_drake.policies.house_vla import load_house_policy
    from knows_drake.policies.training import PreloadedFrames, chunk_errors, grounding_accuracy

    dataset = LeRobotDataset("knows-drake/expert-demos", root=data)
    objects = recorded_grounding_objects(data)
    rows = []
    for checkpoint in checkpoints:
        policy = load_house_policy(checkpoint, hooked_layers="all")
        model = policy.model
        row = {"checkpoint": checkpoint, "grounding": model.config.grounding}
        grounding = objects if model.config.grounding else None
        frames = PreloadedFrames(
            dataset, model, model.config.chunk, torch.device("cpu"), grounding=grounding
        )
        row["action_l1"] = chunk_errors(model, frames)["l1"]
        if model.config.grounding:
            row["grounding_accuracy"] = grounding_accuracy(model, frames)
        row["target_attention"] = target_attention(policy, dataset, objects)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a recording with --grounding")
    parser.add_argument("--checkpoint", action="append", required=True, help="a policy folder")
    parser.add_argument("--out", type=Path, help="write the rows here as JSON too")
    args = parser.parse_args(argv)
    rows = run(checkpoints=args.checkpoint, data=args.data)
    for row in rows:
        attention = row["target_attention"]
        accuracy = row.get("grounding_accuracy", {})
        print(
            f"{row['checkpoint']}: action L1 {row['action_l1']:.4f}, grounding point accuracy "
            f"{accuracy.get('point_accuracy', 'n/a')} (per role {accuracy.get('per_role', {})}); "
            f"target mass while reaching: best unit {attention['best_unit']} "
            f"{attention['best_mass']:.3f}, mean {attention['mean_mass']:.3f}, "
            f"chance {attention['chance']:.3f} ({attention['frames']} frames)"
        )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
