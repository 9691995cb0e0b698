"""Checks every episode of our benchmark for obstacles or pedestals that start inside something
(the robot, an object, a fixture), deeper than 1 mm, before any settling step.

One JSON line per cell (suite/task/level) with the offending (obstacle, other) pairs and their
episodes; an empty "overlaps" means the cell is clean. About 20 s per cell on 2 CPU cores.

    python benchmarks/layout_overlaps.py                 # all 48 cells
    python benchmarks/layout_overlaps.py --cells object:0:I,spatial:3:I
"""

from __future__ import annotations

import argparse
import json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", default="", help="suite:task:level,... (default: all)")
    args = parser.parse_args(argv)
    from knows_drake.benchmark.scenarios import episode_scenarios, initial_overlaps, make_scene

    cells = [
        (suite, task, level)
        for suite in ("spatial", "object", "goal", "long")
        for task in range(4)
        for level in ("I", "II", "III")
    ]
    if args.cells:
        cells = [(s, int(t), lv) for s, t, lv in (c.split(":") for c in args.cells.split(","))]
    clean = 0
    for suite, task, level in cells:
        scenarios = episode_scenarios(suite, task, level)
        scene = make_scene(scenarios[0])
        found: dict[str, list[int]] = {}
        for scenario in scenarios:
            for obstacle, other, _ in initial_overlaps(scene, scenario):
                found.setdefault(f"{obstacle}~{other}", []).append(scenario.episode)
        scene.close()
        clean += not found
        print(json.dumps({"cell": f"{suite}/{task}/{level}", "overlaps": found}), flush=True)
    print(f"{clean}/{len(cells)} cells clean")
    return 0 if clean == len(cells) else 1


if __name__ == "__main__":
    raise SystemExit(main())
