"""python -m knows_drake.select_heads: choose the attention unit KNOWS reads.

Runs a few episodes per task with a ground-truth safety filter (the `naive` method: the active
obstacle's true ellipsoid), so that the policy behaves as it would unobstructed; at every chunk
it recomputes the grids of every (layer, head) for both cameras from the hooked layer inputs
and scores each unit by the attention mass on the phase-appropriate object (the target while
reaching, the destination once the target is lifted), projected from ground-truth ellipsoids
(the paper's criterion, `--criterion mass`), and by the share of frames in which that object
holds more of the unit's mass than every other movable object (`--criterion lead`: what the
target estimator's argmax needs). Saves a layer x head heatmap per camera, both scores as JSON
and, with --write, the best agent-view unit by the chosen criterion into the checkpoint's
config.json.

    python -m knows_drake.select_heads --checkpoint runs/house_vla/policy \\
        --cells spatial:0:I,object:0:I --episodes 2 --out runs/heads --write
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from knows_drake.attention.extraction import all_grids
from knows_drake.attention.head_selection import (
    CRITERIA,
    HeadScores,
    leads,
    object_masses,
    phase_objects,
    save_heatmaps,
    task_phase,
    write_attention_unit,
)
from knows_drake.benchmark.ground_truth import ground_truth_ellipsoid, libero_filter_config
from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
from knows_drake.benchmark.tasks import parse_cells
from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
from knows_drake.evaluation import EpisodeRunner
from knows_drake.policies.house_vla import SHIPPED_CHECKPOINT, load_house_policy
from knows_drake.policies.loading import default_actions_per_chunk
from knows_drake.systems.vla_policy import VlaPolicy
from knows_drake.values import AGENTVIEW, WRIST

CAMERAS = ("agentview", "wrist")


def score_episodes(
    checkpoint, cells, episodes, *, image_size=128, actions_per_chunk=None, max_steps=None
):
    """HeadScores over `episodes` of each (suite, task, level) cell, and a per-episode log
    (`max_steps` cuts episodes short, e.g. for tests)."""
    policy = load_house_policy(checkpoint, hooked_layers="all")
    config = policy.model.config
    scores = HeadScores(config.layers, config.heads)
    log = []
    for suite, task, level in cells:
        scenarios = episode_scenarios(suite, task, level, episodes=tuple(episodes))
        scene = make_scene(scenarios[0], image_size=image_size)
        block = VlaPolicy(
            policy, scenarios[0].instruction,
            actions_per_chunk=actions_per_chunk or default_actions_per_chunk("house"),
        )  # fmt: skip
        diagram = MakeSafeLiberoDiagram("naive", scene, block, filter_config=libero_filter_config())
        runner = EpisodeRunner("naive", diagram, scene, str(checkpoint))
        for scenario in scenarios:
            start = {}

            def on_step(step, scene, context, scenario=scenario, start=start, block=block):
                if max_steps is not None and step > max_steps:
                    raise StopIteration  # the runner ends the episode (as errored)
                policy_step = block.GetOutputPort("policy_step").Eval(
                    block.GetMyContextFromRoot(context)
                )
                if policy_step.chunk is None:
                    return
                target, destination = scenario.target_object, scenario.destination
                height = scene.object_pose(target).translation[2]
                start.setdefault("height", height)
                phase = task_phase(height, start["height"])
                focus, _ = phase_objects(phase, target, destination)
                ellipsoids = {n: ground_truth_ellipsoid(scene, n) for n in scene_objects(scene)}
                ellipsoids.setdefault(focus, ground_truth_ellipsoid(scene, focus))
                for camera, name in zip(CAMERAS, (AGENTVIEW, WRIST), strict=True):
                    grids = all_grids(policy.model, policy_step.chunk, scenario.instruction, camera)
                    masses = object_masses(grids, ellipsoids, scene.camera_info(name))
                    scores.add(camera, phase, masses[focus], leads(masses, focus))

            result = runner.run(scenario, on_step=on_step)
            cut = max_steps is not None and result.error.startswith("StopIteration")
            log.append(
                {
                    "key": scenario.key,
                    "success": result.success,
                    "error": "" if cut else result.error,
                }
            )
        scene.close()
    return scores, log


def scene_objects(scene) -> tuple[str, ...]:
    """The objects a unit's attention competes for: every movable object (obstacles too)."""
    return tuple(scene.movable_object_names)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    # Cells to score heads on: tasks the checkpoint learned (pass your own checkpoint's).
    parser.add_argument("--cells", default="spatial:0:I,spatial:1:I,object:1:I,object:3:I")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per cell")
    parser.add_argument("--out", type=Path, default=Path("runs/heads"))
    parser.add_argument("--write", action="store_true", help="store the unit in the checkpoint")
    parser.add_argument(
        "--criterion", choices=CRITERIA, default="mass",
        help="mass: mean mass on the task object (the paper's); lead: share of frames in which "
        "it holds the most mass of all objects",
    )  # fmt: skip
    parser.add_argument(
        "--actions-per-chunk", type=int, default=default_actions_per_chunk("house"),
        help="actions the policy executes per chunk while it is scored",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.actions_per_chunk < 1:
        parser.error("--actions-per-chunk must be at least 1")
    checkpoint = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    try:
        cells = parse_cells(args.cells)
    except ValueError as error:
        parser.error(str(error))
    scores, log = score_episodes(
        checkpoint, cells, range(args.episodes), actions_per_chunk=args.actions_per_chunk
    )
    args.out.mkdir(parents=True, exist_ok=True)
    layer, head = scores.best("agentview", args.criterion)
    summary = {
        "criterion": args.criterion,
        "best_agentview_unit": [layer, head],
        **{f"best_agentview_unit_by_{c}": list(scores.best("agentview", c)) for c in CRITERIA},
        "episodes": log,
        **scores.to_json(),
    }
    (args.out / "head_scores.json").write_text(json.dumps(summary, indent=1))
    paths = save_heatmaps(scores, args.out)
    print(f"best agent-view unit: layer {layer}, head {head}; heatmaps: {[str(p) for p in paths]}")
    if args.write:
        write_attention_unit(
            checkpoint, layer, head, cells=args.cells, episodes=args.episodes,
            actions_per_chunk=args.actions_per_chunk, criterion=args.criterion,
            mean_mass=float(scores.mean("agentview")[layer, head]),
            lead_share=float(scores.mean("agentview", criterion="lead")[layer, head]),
        )  # fmt: skip
        print(f"written into {checkpoint / 'config.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
