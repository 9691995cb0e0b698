"""How far LIBERO's OSC carries one commanded end-effector step, against its predictions.

Runs the privileged scripted expert on standard LIBERO tasks (and, with --noise, the same with
Gaussian noise on its action, for less regular motion) and at every control step compares the
end effector's realised motion with:

- commanded: the commanded delta itself, which the CBF-QP's certificate takes as the motion;
- model: knows_drake.cbf.osc_response.OscResponse (the OSC's gains, alpha d + beta v0, v0 the
  velocity E carries into the step);
- model + pivot: the translation as the model's plus the site's swing about a pivot p_EP fixed in
  E (fitted here): the OSC decouples translation and rotation only approximately, so a rotation
  phi (the model's, alpha dtheta + beta w0) also moves the site by phi x R_WE (-p_EP);
- fitted: the two-term form with alpha and beta fitted here by least squares (translation and
  rotation apart), to show how much of the error the form itself leaves.

Errors per step: |realised - predicted| of the translation [mm] and of the rotation vector
[mrad], median / p95 / p99 / max.

    MUJOCO_GL=egl .venv/bin/python benchmarks/osc_response.py [--episodes 2] [--noise 0.3]
"""

import argparse
import json
import time

import numpy as np

from knows_drake.cbf.osc_response import OscResponse
from knows_drake.policies.expert_motion import expert_steps, start_expert_episode
from knows_drake.sim.libero_scene import LiberoScene
from knows_drake.sim.libero_setup import suite_task_names, task_bddl_file

TASKS = (("libero_spatial", 0), ("libero_spatial", 1), ("libero_object", 1), ("libero_object", 3))


def run_episode(scene, suite, task, episode, *, noise, max_steps, rng) -> list[np.ndarray]:
    """Per step: [commanded (6), velocity at the start (6), realised (6), R_WE (9)]."""
    expert = start_expert_episode(scene, suite, task, episode)
    return [
        np.concatenate([s.commanded, s.V_WE, s.realised, s.X_WE.rotation.reshape(-1)])
        for s in expert_steps(scene, expert, noise=noise, max_steps=max_steps, rng=rng)
    ]


def fit(commanded, velocity, realised) -> tuple[float, float]:
    """Least-squares (alpha, beta) of realised = alpha commanded + beta velocity, all axes."""
    A = np.stack([commanded.reshape(-1), velocity.reshape(-1)], axis=1)
    (alpha, beta), *_ = np.linalg.lstsq(A, realised.reshape(-1), rcond=None)
    return float(alpha), float(beta)


def skew(v) -> np.ndarray:
    """[v]x for each row of v (n, 3) -> (n, 3, 3)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    return out - out.transpose(0, 2, 1)


def fit_pivot(rotation, R_WE, residual) -> np.ndarray:
    """Least-squares p_EP with residual = rotation x R_WE (-p_EP), stacked over the steps."""
    A = -(skew(rotation) @ R_WE).reshape(-1, 3)
    p_EP, *_ = np.linalg.lstsq(A, residual.reshape(-1), rcond=None)
    return p_EP


def errors(realised, predicted, scale) -> list[float]:
    e = np.linalg.norm(realised - predicted, axis=1) * scale
    return [round(float(x), 3) for x in np.percentile(e, [50, 95, 99, 100])]


def report(data, alpha, beta) -> dict:
    """Prints and returns the table of the three predictions' errors over `data`'s steps."""
    table = {}
    commanded, velocity, realised = data[:, 0:6], data[:, 6:12], data[:, 12:18]
    R_WE = data[:, 18:27].reshape(-1, 3, 3)
    modelled = alpha * commanded + beta * velocity
    p_EP = fit_pivot(modelled[:, 3:], R_WE, realised[:, :3] - modelled[:, :3])
    swing = np.cross(modelled[:, 3:], R_WE @ -p_EP)
    table["pivot_p_EP"] = [round(float(x), 4) for x in p_EP]
    print(f"pivot p_EP {np.round(p_EP, 4).tolist()} m")
    print("| motion | prediction | alpha | beta [ms] | error p50 / p95 / p99 / max |")
    print("|---|---|---|---|---|")
    for motion, axes, scale, unit in (
        ("translation", slice(0, 3), 1e3, "mm"),
        ("rotation", slice(3, 6), 1e3, "mrad"),
    ):
        a_fit, b_fit = fit(commanded[:, axes], velocity[:, axes], realised[:, axes])
        predictions = {
            "commanded": (1.0, 0.0, commanded[:, axes]),
            "model": (alpha, beta, modelled[:, axes]),
            "fitted": (a_fit, b_fit, a_fit * commanded[:, axes] + b_fit * velocity[:, axes]),
        }
        if motion == "translation":
            predictions["model + pivot"] = (alpha, beta, modelled[:, axes] + swing)
        table[motion] = {}
        for name, (a, b, predicted) in predictions.items():
            e = errors(realised[:, axes], predicted, scale)
            table[motion][name] = {"alpha": a, "beta": b, "error": e}
            print(
                f"| {motion} | {name} | {a:.4f} | {b * 1e3:.2f} | "
                f"{' / '.join(f'{x:.2f}' for x in e)} {unit} |"
            )
        moved = np.percentile(np.linalg.norm(realised[:, axes], axis=1) * scale, [50, 95])
        table[motion]["moved_p50_p95"] = [round(float(x), 3) for x in moved]
        print(f"| {motion} | (realised) | | | {moved[0]:.2f} / {moved[1]:.2f} {unit} |")
    return table


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task and noise")
    parser.add_argument("--noise", type=float, default=0.3, help="std of the noisy runs' action")
    parser.add_argument("--max-steps", type=int, default=220)
    parser.add_argument("--json", help="append the table as one JSON line to this file")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    steps, noises, started = [], [], time.perf_counter()
    for suite, task in TASKS:
        scene = LiberoScene(task_bddl_file(suite, suite_task_names(suite)[task]), cameras=())
        for noise in (0.0, args.noise):
            for episode in range(args.episodes):
                episode_steps = run_episode(
                    scene, suite, task, episode, noise=noise, max_steps=args.max_steps, rng=rng
                )
                steps += episode_steps
                noises += [noise] * len(episode_steps)
        scene.close()
    print(f"{len(steps)} steps in {time.perf_counter() - started:.0f} s")
    alpha, beta = OscResponse().gains()
    print(f"model gains alpha {alpha:.4f}, beta {beta * 1e3:.2f} ms")
    table = {"steps": len(steps), "model_gains": [alpha, beta]}
    noises = np.array(noises)
    for name, chosen in (
        ("expert", noises == 0.0),
        (f"expert + noise {args.noise}", noises > 0.0),
        ("all", noises >= 0.0),
    ):
        print(f"\n{name}, {chosen.sum()} steps:")
        table[name] = report(np.array(steps)[chosen], alpha, beta)
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps(table) + "\n")


if __name__ == "__main__":
    main()
