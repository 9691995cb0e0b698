"""python -m knows_drake.train: train the house VLA on a demonstration LeRobotDataset
(knows_drake.policies.training).

    python -m knows_drake.train --data data/demos --out runs/house_vla --steps 20000
    python -m knows_drake.train --data data/clean --data data/dart05 --out runs/mixed
    python -m knows_drake.train --data data/demos --out runs/tiny --steps 200 --width 64
    python -m knows_drake.train --data data/grounded --out runs/grounded --grounding-fraction 0.5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from knows_drake.policies.training import TrainConfig, train


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    defaults = TrainConfig(data=Path(), out=Path())
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "data":
            parser.add_argument(
                flag, type=Path, action="append", required=True,
                help="a LeRobotDataset folder; repeat to train on several recordings together",
            )  # fmt: skip
        elif f.name == "out":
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
