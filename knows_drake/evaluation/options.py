"""What one evaluation run is: a SafeLIBERO cell, its methods and episodes, the policy and the
filter's settings; YAML-loadable like Drake's scenario dataclasses."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from knows_drake.workers import BACKENDS

# house: the shipped house VLA; idle: holds still (measures the displacement rule's false
# alarms); expert: the privileged scripted expert. House-VLA and pi0.5 checkpoints, hub ids and
# ws:// policy servers are accepted too (knows_drake.policies.loading).
POLICIES = ("house", "expert", "idle")


@dataclass(frozen=True)
class EvaluationOptions:
    suite: str = "spatial"
    task: int = 0
    level: str = "II"
    methods: tuple[str, ...] = ("no_cbf", "naive")
    episodes: tuple[int, ...] = tuple(range(5))
    policy: str = "house"
    actions_per_chunk: int | None = None  # of a VLA's chunk; None: VLA_DEFAULTS for its backend
    attention_unit: tuple[int, int] | None = None  # (layer, head) KNOWS reads; None: the config's
    device: str | None = None  # of the VLA; None: cuda for pi0.5 when present, else cpu
    # pi0.5's attention kernels: "sdpa" (fused) or lerobot's "eager"; the same actions within
    # bf16 rounding (benchmarks/RESULTS.md, pi0.5 latency).
    attention_kernels: str = "sdpa"
    # The VLA's compiled inference (PI05_COMPILE_MODES, house VLA and pi0.5): "none" runs the
    # eager path; the others compile / capture the chunk once when the policy loads (README).
    compile_mode: str = "none"
    workers: int = 1
    results: Path | None = None
    safelibero_root: Path | None = None
    solver: str = "osqp"
    image_size: int = 128
    # Where a new obstacle's virtual normal starts (CbfQpConfig.initial_normal).
    initial_normal: str = "separating"
    # The robot body the filter protects (CbfQpConfig.robot_body): "end_effector" (one ellipsoid),
    # "gripper" (hand and fingers) or "arm" (the gripper and arm links 3-6).
    robot_body: str = "end_effector"
    # Filtered methods: the recovery asked of each step inside the safety margin [m]
    # (CbfQpConfig.recovery_step); 0: none, the paper's condition.
    recovery_step: float = 0.0
    # Filtered methods: the plant model the certificate predicts steps with (CbfQpConfig.plant):
    # "kinematic" (E moves by the commanded delta, the paper's) or "osc" (LIBERO's OSC's response).
    plant: str = "kinematic"
    # Whose masks tracked methods read: "simulator" (its instance segmentation) or "learned"
    # (knows_drake.perception.learned, the shipped weights).
    segmenter: str = "simulator"
    # How tracked methods' t = 0 fits treat the far side no camera sees (TrackerConfig.hidden_side):
    # "visible" (the visible points alone) or "mirrored" (completed behind the mid-plane).
    hidden_side: str = "visible"
    # Methods that do not read attention: also record it, through a tracker and the attention
    # target estimator whose outputs are only exported (MakeSafeLiberoDiagram's
    # passive_attention); control is the method's own.
    passive_attention: bool = False
    # Where episodes run (knows_drake.workers.BACKENDS): "process", this host's spawned pool, or
    # "ray", one task per episode job on the cluster at ray_address ("auto", "HOST:PORT"; None:
    # a local one of `workers` CPUs; there `workers` 0 means as many as the cluster's CPUs).
    backend: str = "process"
    ray_address: str | None = None
    gpus_per_worker: float = 0.0  # ray: GPUs each task declares (for a VLA run inside it)
    max_retries: int = 1  # ray: resubmissions of a job whose worker or node died
    # ws:// servers of `policy` (e.g. one per GPU): jobs go to them round-robin, and the rows
    # still name `policy`, which the servers must serve.
    policy_servers: tuple[str, ...] = ()

    @property
    def results_path(self) -> Path:
        if self.results is not None:
            return self.results
        source = "original_" if self.safelibero_root else ""
        return Path("results") / f"{source}{self.suite}_{self.task}_{self.level}.jsonl"


def add_filter_setting_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that set up the filter and the tracker, recorded in every result row (rows
    without a field ran with its default; resuming skips only rows of the same setting), shared
    by the run command and the sweep."""
    from knows_drake.cbf.qp import PLANTS
    from knows_drake.perception.learned import SEGMENTERS  # lazy: torch
    from knows_drake.perception.tracker import HIDDEN_SIDE_MODELS
    from knows_drake.values import ROBOT_BODIES

    parser.add_argument(
        "--robot-body", choices=ROBOT_BODIES, default="end_effector",
        help="filtered methods: what the filter keeps away from obstacles: one end-effector "
        "ellipsoid, the gripper's hand and fingers, or the gripper and arm links 3-6",
    )  # fmt: skip
    parser.add_argument(
        "--recovery-step", type=float, default=0.0, metavar="METRES",
        help="filtered methods: inside the safety margin each step must recover this much (the "
        "realised barrier's shortfall it absorbs), 0 for none; e.g. 0.003",
    )  # fmt: skip
    parser.add_argument(
        "--plant", choices=PLANTS, default="kinematic",
        help="filtered methods: the motion the certificate predicts for a command: the "
        "commanded delta itself, or LIBERO's OSC's response to it from E's velocity",
    )  # fmt: skip
    parser.add_argument(
        "--initial-normal", choices=("separating", "centre"), default="separating",
        help="filtered methods: where each new obstacle's virtual normal starts: the best "
        "separating hyperplane's or along c_R - c_O",
    )  # fmt: skip
    parser.add_argument(
        "--segmenter", choices=SEGMENTERS, default="simulator",
        help="tracked methods: the masks the tracker reads, the simulator's instance "
        "segmentation or the learned segmenter",
    )  # fmt: skip
    parser.add_argument(
        "--hidden-side", choices=HIDDEN_SIDE_MODELS, default="visible",
        help="tracked methods: the objects' far side, which no camera sees, in the t = 0 "
        "ellipsoid fits: left out (the visible points alone) or mirrored behind the object",
    )  # fmt: skip


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that choose where episodes run (knows_drake.workers), shared by the run
    command and the sweep."""
    parser.add_argument(
        "--backend", choices=BACKENDS, default="process",
        help="where episodes run: this host's processes, or one Ray task each",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", help="--backend ray: the cluster's head (auto, or HOST:PORT); default: "
        "a local Ray of --workers CPUs",
    )  # fmt: skip
    parser.add_argument(
        "--ray-gpus", type=float, default=0.0,
        help="--backend ray: GPUs each episode task holds (a VLA run inside the worker)",
    )  # fmt: skip


def episode_list(text: str) -> tuple[int, ...]:
    """'5' -> episodes 0..4; '10-19' -> 10..19; '3,7,9' -> those (an argparse type)."""
    try:
        if "-" in text:
            first, last = (int(x) for x in text.split("-"))
            return tuple(range(first, last + 1))
        if "," in text:
            return tuple(int(x) for x in text.split(","))
        return tuple(range(int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--episodes {text!r}: give a count (5), a range (10-19) or a list (3,7,9)"
        ) from None
