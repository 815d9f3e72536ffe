"""``hil experiment peg-learning``: seed 000's peg-in-hole learning curve (Fig. 7) in the pybullet world.

An :class:`~learners.srv_backprop.SRVBackpropNetwork` (11 inputs, two hidden layers of 30 sigmoid
units, 5 SRV outputs) learns on-line, one update per step, across ``--trials`` trials of at most 100
steps in :class:`~sim_backends.bullet.peg.PegWorld`; the reinforcement is the paper's evaluation
(:func:`hil.tasks.peg.evaluation`). Per trial: final evaluation, success, insertion time (steps).

Network interface (choices the paper leaves open): inputs are the 11 sensed values divided by
``INPUT_SCALE`` (mm/5, deg/5, N/5, N m/0.5) so the sigmoids are not saturated; the 5 SRV outputs are
clipped to [-1, 1] and scaled by ``STEP_LIMIT`` into a position command *relative to the current
sensed command frame* (x, y: 0.5 mm, z: 1 mm, tilts: 0.5 deg per step), so that a zero output holds
the peg still.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

INPUT_SCALE = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.5, 0.5, 0.5])
STEP_LIMIT = np.array([0.5, 0.5, 1.0, 0.5, 0.5])  # mm, mm, mm, deg, deg per step at |output| = 1
SMOOTH = 25  # Fig. 7: "a moving-average window of 25 consecutive values"


LEARNING_RATE = 0.05
"""Learning rate of the hidden layers, the SRV outputs and the r_hat weights (the paper gives none).
Success over trials 400-800 (seed 0): 0.05 -> 22.5 %, 0.01 -> 2.5 %, 0.005 -> 8 %; 0.02 with
``--sigma-scale 0.5`` -> 98.5 % on seed 0 but 8, 23 and 2 % on seeds 1-3: not yet a robust setting."""
SIGMA_SCALE = 1.0
"""Exploration sigma = SIGMA_SCALE * s(r_hat); 1.0 is the paper's SRV unit."""


def run_trials(
    seed: int,
    trials: int,
    progress: bool = True,
    *,
    learning_rate: float = LEARNING_RATE,
    sigma_scale: float = SIGMA_SCALE,
) -> dict[str, list[float]]:
    """Run ``trials`` learning trials; returns per-trial final evaluation, success (0/1) and steps."""
    from hil.tasks.peg import PegTask
    from learners.srv_backprop import SRVBackpropNetwork
    from sim_backends.bullet.peg import N_COMMAND, N_SENSED, PegWorld

    rng = np.random.default_rng(seed)
    net = SRVBackpropNetwork(
        N_SENSED,
        rng,
        hidden=(30, 30),
        n_outputs=N_COMMAND,
        action_low=-1.0,
        action_high=1.0,
        alpha_hidden=learning_rate,
        alpha_output=learning_rate,
        beta=learning_rate,
        sigma_scale=sigma_scale,
    )
    task = PegTask()
    out: dict[str, list[float]] = {"final_evaluation": [], "success": [], "steps": []}
    t0 = time.monotonic()
    with PegWorld(seed=seed + 1) as world:
        for trial in range(trials):
            sensed = world.reset()
            task.reset()
            x = sensed / INPUT_SCALE
            while True:
                action = net.act(x)
                sensed = world.step(world.command + action * STEP_LIMIT)
                ev = task.evaluate(sensed, world.depth_mm())
                x = sensed / INPUT_SCALE
                net.learn(ev.reinforcement, x, ev.success)
                if ev.done:
                    break
            net.end_episode()
            out["final_evaluation"].append(ev.reinforcement)
            out["success"].append(float(ev.success))
            out["steps"].append(float(ev.steps))
            if progress and (trial + 1) % 25 == 0:
                ev25, ok25 = np.mean(out["final_evaluation"][-25:]), np.mean(out["success"][-25:])
                print(
                    f"peg-learning: trial {trial + 1}/{trials}, last 25: evaluation {ev25:.3f}, "
                    f"success {ok25:.2f}, steps {np.mean(out['steps'][-25:]):.1f} "
                    f"({time.monotonic() - t0:.0f} s)",
                    file=sys.stderr,
                )
    return out


def summarize(results: dict[str, list[float]], seed: int, wall_s: float) -> dict[str, Any]:
    """Summary: means over trials 400-800 (1-based 401..800, or the last half if fewer), insertion times."""
    ev = np.asarray(results["final_evaluation"])
    ok = np.asarray(results["success"]) > 0.5
    steps = np.asarray(results["steps"])
    n = ev.size
    lo = 400 if n > 400 else n // 2
    successful = steps[ok]
    return {
        "seed": seed,
        "trials": n,
        "wall_time_s": wall_s,
        "window": [lo, n],
        "mean_final_evaluation_window": float(np.mean(ev[lo:])) if n > lo else float("nan"),
        "success_rate_window": float(np.mean(ok[lo:])) if n > lo else float("nan"),
        "success_rate_all": float(np.mean(ok)) if n else float("nan"),
        "mean_insertion_steps_first_100_successful": float(np.mean(successful[:100]))
        if successful.size
        else None,
        "mean_insertion_steps_last_100_trials": float(np.mean(steps[-100:])) if n else None,
        "target": {"mean_final_evaluation": 0.95, "success_rate": 0.95},
        "met": bool(n > lo and np.mean(ev[lo:]) >= 0.95 and np.mean(ok[lo:]) >= 0.95),
        "per_trial": results,
    }


def _smooth(values: np.ndarray) -> np.ndarray:
    """Trailing moving average over up to SMOOTH values."""
    c = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, values.size + 1)
    lo = np.maximum(0, idx - SMOOTH)
    return (c[idx] - c[lo]) / (idx - lo)


def plot(results: dict[str, list[float]], path: Path) -> None:
    """Fig. 7: (a) smoothed final evaluation, (b) smoothed insertion time, per trial."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = np.asarray(results["final_evaluation"])
    steps = np.asarray(results["steps"])
    trial = np.arange(1, ev.size + 1)
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a.plot(trial, _smooth(ev))
    a.set_ylabel("final evaluation (25-trial mean)")
    a.set_ylim(0, 1.05)
    b.plot(trial, _smooth(steps))
    b.set_ylabel("insertion time, steps (25-trial mean)")
    b.set_xlabel("trial")
    fig.suptitle("peg-in-hole learning (seed 000 Fig. 7), pybullet")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment peg-learning`` sub-parser."""
    parser.add_argument("--seed", type=int, default=0, help="seed of the network, starts and noise")
    parser.add_argument("--trials", type=int, default=800, help="number of trials (paper: 800)")
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write peg_learning.png here")
    parser.add_argument("--learning-rate", type=float, default=LEARNING_RATE, help="all three rates")
    parser.add_argument(
        "--sigma-scale", type=float, default=SIGMA_SCALE, help="exploration scale (1 = the paper's SRV unit)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0)."""
    from hil.cli import write_json_atomic

    t0 = time.monotonic()
    results = run_trials(
        args.seed,
        args.trials,
        progress=not args.quiet,
        learning_rate=args.learning_rate,
        sigma_scale=args.sigma_scale,
    )
    summary = summarize(results, args.seed, time.monotonic() - t0)
    summary["learning_rate"], summary["sigma_scale"] = args.learning_rate, args.sigma_scale
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    if args.plots is not None:
        plot(results, args.plots / "peg_learning.png")
    print(
        f"peg-learning: {summary['trials']} trials in {summary['wall_time_s']:.0f} s; trials "
        f"{summary['window'][0]}-{summary['window'][1]}: "
        f"evaluation {summary['mean_final_evaluation_window']:.3f}, "
        f"success {summary['success_rate_window']:.3f}; target met: {summary['met']}",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point until the CLI wires the sub-command."""
    parser = argparse.ArgumentParser(prog="peg-learning", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
