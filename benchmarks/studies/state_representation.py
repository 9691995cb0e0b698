"""Does a house-VLA checkpoint depend on how its state writes the gripper's orientation?

LIBERO's 8-D state holds the orientation as an axis-angle vector v. A gripper pointing down is
a rotation of about pi, where v and its antipode -v (2 pi - |v|) / |v| are the same rotation
and either may be written. This benchmark runs No CBF episodes twice, once with the state as
recorded and once with every orientation replaced by its antipode, and prints both success
rates: a policy that reads the rotation (e.g. `state_encoding="rotation_6d"`) scores the same
twice; one that reads the vector's sign does not (benchmarks/RESULTS.md, "One-off studies").

    python benchmarks/studies/state_representation.py --cell object:3:I --episodes 30,31,32
"""

from __future__ import annotations

import argparse

from knows_drake.benchmark.tasks import parse_cells
from knows_drake.evaluation.studies import AntipodalState


def run(*, cell: str, episodes, policy: str = "house") -> dict[str, list[bool]]:
    from knows_drake.benchmark.scenarios import episode_scenarios, make_scene
    from knows_drake.diagrams.safelibero import MakeSafeLiberoDiagram
    from knows_drake.evaluation import EpisodeRunner
    from knows_drake.policies.loading import VLA_DEFAULTS, load_vla
    from knows_drake.systems.vla_policy import VlaPolicy

    ((suite, task, level),) = parse_cells(cell)
    scenarios = episode_scenarios(suite, task, level, tuple(episodes))
    actions_per_chunk, image_size = VLA_DEFAULTS["house"]
    scene = make_scene(scenarios[0], image_size=image_size)
    vla = load_vla(policy, hooked_layers=())
    runners = {
        variant: EpisodeRunner(
            "no_cbf",
            MakeSafeLiberoDiagram(
                "no_cbf",
                scene,
                VlaPolicy(wrapped, scenarios[0].instruction, actions_per_chunk=actions_per_chunk),
            ),
            scene,
            policy,
        )
        for variant, wrapped in (("recorded", vla), ("antipodal", AntipodalState(vla)))
    }
    successes = {variant: [] for variant in runners}
    for scenario in scenarios:
        for variant, runner in runners.items():
            result = runner.run(scenario)
            successes[variant].append(bool(result.success))
            print(f"{scenario.key} {variant}: success {result.success}", flush=True)
    return successes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cell", default="object:3:I")
    parser.add_argument("--episodes", default="30,31,32")
    parser.add_argument("--policy", default="house")
    args = parser.parse_args(argv)
    episodes = [int(e) for e in args.episodes.split(",")]
    successes = run(cell=args.cell, episodes=episodes, policy=args.policy)
    for variant, values in successes.items():
        print(f"{variant:10s} {sum(values)}/{len(values)} successes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
