"""Which (layer, head) to read (paper section 3.4, Figure 2): score every unit by how much of its
action-query attention falls on the object the task is about at that moment, the target while
reaching it and the destination while placing it, measured with ground-truth ellipsoids.

Framework-free: `object_masses` turns one chunk's grids of every unit into per-object attention
masses; `HeadScores` accumulates them per camera and phase and names the best unit;
`write_attention_unit` stores it in a house-VLA checkpoint's config.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from knows_drake.attention.target import project_ellipsoids, rasterise_scene
from knows_drake.geometry import Ellipsoid

PHASES = ("reach", "place")
LIFTED_M = 0.03  # the target counts as picked up once 3 cm above where it started


def task_phase(target_height: float, start_height: float) -> str:
    """'reach' until the target has been lifted LIFTED_M above its start, then 'place'."""
    return "place" if target_height > start_height + LIFTED_M else "reach"


def phase_objects(phase: str, target: str, destination: str | None) -> tuple[str, str | None]:
    """(the object the policy should attend to in `phase`, the other task object): the target
    while reaching (or when the task has no destination object), the destination while
    placing."""
    if phase == "reach" or not destination:
        return target, destination
    return destination, target


def object_masses(
    grids: np.ndarray, ellipsoids: Mapping[str, Ellipsoid], camera
) -> dict[str, np.ndarray]:
    """name -> (layers, heads) attention mass on that object's projected silhouette, for grids
    (layers, heads, g, g) of one camera (overlapping objects each keep their share)."""
    grids = np.asarray(grids, dtype=float)
    if grids.ndim != 4 or grids.shape[2] != grids.shape[3]:
        raise ValueError(f"grids must be (layers, heads, g, g), got {grids.shape}")
    names = list(ellipsoids)
    if not names:
        return {}
    silhouettes = project_ellipsoids(
        np.stack([ellipsoids[n].center for n in names]),
        np.stack([ellipsoids[n].rotation for n in names]),
        np.stack([ellipsoids[n].semi_axes for n in names]),
        camera,
    )
    raster = rasterise_scene(silhouettes, camera.height, camera.width, grids.shape[2])
    return {
        name: np.einsum("lhij,ij->lh", grids, raster.coverage[i]) for i, name in enumerate(names)
    }


CRITERIA = ("mass", "lead")


def leads(masses: Mapping[str, np.ndarray], focus: str) -> np.ndarray:
    """(layers, heads) 1 where `focus` holds more of the unit's mass than any other object of
    `masses` (object_masses' output), else 0: what the target estimator's argmax needs, which
    a high mass alone does not give when the unit spreads it over several objects."""
    others = [m for name, m in masses.items() if name != focus]
    if not others:
        return np.ones_like(masses[focus])
    return (masses[focus] > np.max(others, axis=0)).astype(float)


@dataclass
class HeadScores:
    """Per camera and phase: sums of per-frame attention mass on the phase-appropriate object
    and, where given, of the frames in which that object leads every other one."""

    layers: int
    heads: int
    sums: dict = field(default_factory=dict)  # (camera, phase) -> (layers, heads)
    frames: dict = field(default_factory=dict)  # (camera, phase) -> count
    lead_sums: dict = field(default_factory=dict)  # (camera, phase) -> (layers, heads)

    def add(self, camera: str, phase: str, mass: np.ndarray, lead=None) -> None:
        if phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
        mass = np.asarray(mass, dtype=float)
        shape = (self.layers, self.heads)
        if mass.shape != shape or (lead is not None and np.shape(lead) != shape):
            raise ValueError(f"mass and lead must be {shape}, got {mass.shape}")
        key = (camera, phase)
        self.sums[key] = self.sums.get(key, 0.0) + mass
        self.frames[key] = self.frames.get(key, 0) + 1
        if lead is not None:
            self.lead_sums[key] = self.lead_sums.get(key, 0.0) + np.asarray(lead, dtype=float)

    def mean(self, camera: str, phase: str | None = None, criterion: str = "mass") -> np.ndarray:
        """Per unit, the mean per-frame mass ("mass") or the share of frames in which the
        object leads ("lead"); phase None: both phases, each weighted by its frames."""
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
        sums = self.sums if criterion == "mass" else self.lead_sums
        phases = PHASES if phase is None else (phase,)
        keys = [(camera, p) for p in phases if (camera, p) in sums]
        if not keys:
            raise ValueError(
                f"no frames recorded for camera {camera!r}, phase {phase} ({criterion})"
            )
        return sum(sums[k] for k in keys) / sum(self.frames[k] for k in keys)

    def best(self, camera: str = "agentview", criterion: str = "mass") -> tuple[int, int]:
        """The (layer, head) with the highest score over both phases (the paper's: mass)."""
        score = self.mean(camera, criterion=criterion)
        layer, head = np.unravel_index(int(np.argmax(score)), (self.layers, self.heads))
        return int(layer), int(head)

    def to_json(self) -> dict:
        record = {
            "layers": self.layers,
            "heads": self.heads,
            "mean": {
                f"{camera}/{phase}": self.mean(camera, phase).tolist()
                for camera, phase in self.sums
            },
            "frames": {f"{camera}/{phase}": n for (camera, phase), n in self.frames.items()},
        }
        if self.lead_sums:
            record["lead"] = {
                f"{camera}/{phase}": self.mean(camera, phase, "lead").tolist()
                for camera, phase in self.lead_sums
            }
        return record


def save_heatmaps(scores: HeadScores, directory) -> list[Path]:
    """One PNG per camera: layer x head mean mass, reach | place | both."""
    import matplotlib  # lazy: optional (dev extra), ~1 s; only the heatmaps need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for camera in sorted({camera for camera, _ in scores.sums}):
        panels = [p for p in PHASES if (camera, p) in scores.sums] + [None]
        figure, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.2))
        for axis, phase in zip(np.atleast_1d(axes), panels, strict=True):
            image = axis.imshow(scores.mean(camera, phase), cmap="viridis", aspect="auto")
            axis.set(xlabel="head", ylabel="layer", title=phase or "both phases")
            figure.colorbar(image, ax=axis, fraction=0.046)
        figure.suptitle(f"{camera}: attention mass on the task object")
        figure.tight_layout()
        path = directory / f"heads_{camera}.png"
        figure.savefig(path, dpi=120)
        plt.close(figure)
        paths.append(path)
    return paths


def write_attention_unit(checkpoint, layer: int, head: int, **evidence) -> None:
    """Stores (layer, head) as the checkpoint's attention unit (config.json, in place), with
    `evidence` (e.g. scores, episodes) under metadata.head_selection."""
    path = Path(checkpoint) / "config.json"
    record = json.loads(path.read_text())
    config = record["config"]
    if not (0 <= layer < config["layers"] and 0 <= head < config["heads"]):
        raise ValueError(f"no unit ({layer}, {head}) in a {config['layers']} x {config['heads']}")
    config["attention_layer"], config["attention_head"] = int(layer), int(head)
    record.setdefault("metadata", {})["head_selection"] = evidence
    path.write_text(json.dumps(record, indent=1))
