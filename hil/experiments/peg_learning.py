"""``hil experiment peg-learning``: seed 000's peg-in-hole learning curve (Fig. 7) in the pybullet world.

An :class:`~learners.srv_backprop.SRVBackpropNetwork` (11 inputs, two hidden layers of 30 sigmoid
units, 5 SRV outputs) learns on-line, one update per step, across ``--trials`` trials of at most 100
steps in :class:`~sim_backends.bullet.peg.PegWorld`; the reinforcement is the paper's evaluation
(:func:`hil.tasks.peg.evaluation`). Per trial: final evaluation, success, insertion time (steps).

Network interface (choices the paper leaves open): inputs are the 11 sensed values divided by
``INPUT_SCALE`` (mm/5, deg/5, N/5, N m/0.5) so the sigmoids are not saturated; the 5 SRV outputs are
clipped to [-1, 1] and mapped to the 5-DOF position command by the selected :class:`Variant`
(``--variant``):

* ``paper`` (the faithful network): linear SRV means, sigma = s(r_hat) (eqs. 1-3), all three
  learning rates 0.05; every output is a step *relative to the current commanded frame*
  (``STEP_LIMIT``: x, y 0.5 mm, z 1 mm, tilts 0.5 deg per step at |output| = 1), so a zero output
  holds the peg still.
* ``nominal-path`` (default, the best measured): the paper's "force-guided insertion strategies that
  cause the manipulator to deviate from its nominal motion path depending on the sensed contact
  forces" read literally. The nominal path is the hole axis *as the robot senses it* (it misses the
  true axis by the trial's positional uncertainty, the backlash offset ``PegWorld.bias_mm``),
  approached from above: the lateral
  outputs (x, y, theta1, theta2) are *absolute* deviations from it (output 1 = 1 mm, 1 deg), z is a
  relative step of 1 mm per unit output on top of a nominal descent of 0.25 mm per step. The SRV
  means are bounded (mu = tanh(theta . h), ``mean_bound`` 1: eq. 1 leaves the mean unbounded, the
  paper's outputs are position commands of a bounded workspace), sigma = 0.35 s(r_hat) with a floor
  of 0.1 (``sigma_min``). Why each part (var/peg/log.md has every run, seed 0 unless noted):
  relative lateral commands integrate the search noise and park x, y at the 10 mm workspace clamp
  (final evaluation capped ~0.82); with linear means (no bound) the means leave the clip [-1, 1]
  and stop exploring (0.600 / 0 %); without the sigma floor the search signal vanishes as r_hat
  nears 1 (0.828 / 47 %), with the paper's full sigma = s(r_hat) the search is too wide
  (0.873 / 64 %); tilts of +-3 deg pressed the peg on the walls (F_max 6-10 kgf during insertions),
  the force penalty then drove the z mean upward until the peg stopped descending (seed 1:
  0.923 / 87 %); without the nominal descent seeds 2 and 3 fail (88, 92 %).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

INPUT_SCALE = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.5, 0.5, 0.5])
STEP_LIMIT = np.array([0.5, 0.5, 1.0, 0.5, 0.5])  # mm, mm, mm, deg, deg per step at |output| = 1
SMOOTH = 25  # Fig. 7: "a moving-average window of 25 consecutive values"


LEARNING_RATE = 0.05
"""Learning rate of the hidden layers, the SRV outputs and the r_hat weights (the paper gives none).

Measured over trials 400-800 (mean final evaluation / success; var/peg/log.md has every run):

* ``paper`` variant at 0.05: seed 0 -> 0.746 / 22.5 %, seed 1 -> 0.812 / 99.8 %, seed 2 ->
  0.760 / 57.5 % (the evaluation is capped by lateral commands drifting to the 10 mm clamp); seed 0
  at 0.01 -> 2.5 %, 0.005 -> 8 %; 0.02 with sigma scale 0.5 -> 0.816 / 98.5 % (seeds 1-3: 8, 23, 2 %).
* ``nominal-path`` variant at 0.05 (nominal path in the sensed frame): seeds 0-7 -> 0.962 / 100 %,
  0.963 / 100 %, 0.964 / 100 %, 0.900 / 74.5 %, 0.952 / 94.5 %, 0.966 / 100 %, 0.965 / 100 %,
  0.837 / 59 %; insertion time (first 100 successful -> last 100 trials) 33.7 -> 25.3,
  30.8 -> 24.6, 31.8 -> 25.4, 32.6 -> 24.7, 36.7 -> 44.1, 28.5 -> 24.7, 33.3 -> 24.2,
  31.4 -> 99.8 steps: the acceptance holds on seeds 0, 1, 2, 5 and 6, not on 3, 4 and 7 (the z
  mean turns upward after force-penalised surface contacts and the peg retreats). (A first
  version put the nominal path on the *true* hole axis, which removes the positional uncertainty
  and succeeded from trial 1; seeds 0-7 then gave 6 of 8.) Lower rates were worse in the earlier
  +-3 deg-tilt form of it: 0.035 -> 2.2, 100, 10.7 % on seeds 0-2; 0.02 (nominal descent
  0.5 mm/step) -> 1.3 %.
"""
SIGMA_SCALE = 1.0
"""Exploration sigma = SIGMA_SCALE * s(r_hat); 1.0 is the paper's SRV unit (``paper`` variant)."""


@dataclass(frozen=True)
class Variant:
    """Learner settings and action interface of one experiment variant (see the module docstring).

    Attributes:
        learning_rate: alpha_hidden = alpha_output = beta.
        sigma_scale, sigma_min: sigma = max(sigma_min, sigma_scale s(r_hat)), in output units.
        mean_bound: SRV means bounded to +-mean_bound by tanh; None = linear (eq. 1).
        absolute: per output (x, y, z, theta1, theta2), True = absolute deviation from the nominal
            path (hole axis, zero tilt), False = step relative to the current commanded frame.
        scale: per output, mm or deg per unit output (absolute: deviation; relative: step).
        z_nominal_mm: nominal descent per step added to the relative z command (mm).
    """

    learning_rate: float
    sigma_scale: float
    sigma_min: float
    mean_bound: float | None
    absolute: tuple[bool, bool, bool, bool, bool]
    scale: tuple[float, float, float, float, float]
    z_nominal_mm: float


VARIANTS: dict[str, Variant] = {
    "paper": Variant(
        learning_rate=LEARNING_RATE,
        sigma_scale=SIGMA_SCALE,
        sigma_min=0.0,
        mean_bound=None,
        absolute=(False, False, False, False, False),
        scale=(0.5, 0.5, 1.0, 0.5, 0.5),  # = STEP_LIMIT
        z_nominal_mm=0.0,
    ),
    "nominal-path": Variant(
        learning_rate=0.05,
        sigma_scale=0.35,
        sigma_min=0.1,
        mean_bound=1.0,
        absolute=(True, True, False, True, True),
        scale=(1.0, 1.0, 1.0, 1.0, 1.0),
        z_nominal_mm=0.25,
    ),
}
DEFAULT_VARIANT = "nominal-path"
"""Best measured (module docstring, var/peg/log.md); ``--variant paper`` is the faithful network."""


def command_from_output(
    variant: Variant, output: np.ndarray, current: np.ndarray, bias_mm: np.ndarray | None = None
) -> np.ndarray:
    """The 5-DOF position command (mm, deg) for the network's clipped outputs.

    Args:
        variant: the action interface.
        output: the emitted SRV outputs, shape (5,), in [-1, 1].
        current: the current commanded frame (x, y, z mm, theta1, theta2 deg).
        bias_mm: the trial's lateral offset between where the robot senses itself and where it is
            (:attr:`PegWorld.bias_mm`, sensed = commanded + bias). The nominal path is the hole axis
            *as the robot knows it*, i.e. in its sensed frame: an absolute lateral deviation d puts
            the peg at d - bias, so the nominal path itself misses the hole by the positional
            uncertainty, as on the paper's robot. None: no offset (tests of the mapping only).

    Returns:
        absolute outputs: output * scale (deviation from the nominal axis, minus the bias in x, y);
        relative outputs: current + output * scale, z also minus the nominal descent. The world
        clamps the result.
    """
    scale = np.asarray(variant.scale, dtype=float)
    nominal_step = np.array([0.0, 0.0, -variant.z_nominal_mm, 0.0, 0.0])
    relative = np.asarray(current, dtype=float) + nominal_step + output * scale
    absolute = output * scale
    if bias_mm is not None:
        absolute = absolute - np.array([bias_mm[0], bias_mm[1], 0.0, 0.0, 0.0])
    return np.where(np.asarray(variant.absolute), absolute, relative)


def run_trials(
    seed: int,
    trials: int,
    progress: bool = True,
    *,
    variant: Variant | str = DEFAULT_VARIANT,
) -> dict[str, list[float]]:
    """Run ``trials`` learning trials; returns per-trial final evaluation, success (0/1) and steps.

    Raises:
        KeyError: for an unknown variant name.
    """
    from hil.tasks.peg import PegTask
    from learners.srv_backprop import SRVBackpropNetwork
    from sim_backends.bullet.peg import N_COMMAND, N_SENSED, PegWorld

    v = VARIANTS[variant] if isinstance(variant, str) else variant
    rng = np.random.default_rng(seed)
    net = SRVBackpropNetwork(
        N_SENSED,
        rng,
        hidden=(30, 30),
        n_outputs=N_COMMAND,
        action_low=-1.0,
        action_high=1.0,
        alpha_hidden=v.learning_rate,
        alpha_output=v.learning_rate,
        beta=v.learning_rate,
        sigma_scale=v.sigma_scale,
        sigma_min=v.sigma_min,
        mean_bound=v.mean_bound,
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
                sensed = world.step(command_from_output(v, action, world.command, world.bias_mm))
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
    """Summary: means over trials 400-800 (1-based 401..800, or the last half if fewer), insertion times.

    ``met`` is issue 7's acceptance: mean final evaluation >= 0.95 and success >= 95 % over the
    window, and the mean insertion time (steps, 100 for a failed trial) of the last 100 trials below
    that of the first 100 successful ones (Fig. 7b: insertion time keeps falling).
    """
    ev = np.asarray(results["final_evaluation"])
    ok = np.asarray(results["success"]) > 0.5
    steps = np.asarray(results["steps"])
    n = ev.size
    lo = 400 if n > 400 else n // 2
    successful = steps[ok]
    first = float(np.mean(successful[:100])) if successful.size else None
    last = float(np.mean(steps[-100:])) if n else None
    faster = bool(first is not None and last is not None and last < first)
    window_ok = bool(n > lo and np.mean(ev[lo:]) >= 0.95 and np.mean(ok[lo:]) >= 0.95)
    return {
        "seed": seed,
        "trials": n,
        "wall_time_s": wall_s,
        "window": [lo, n],
        "mean_final_evaluation_window": float(np.mean(ev[lo:])) if n > lo else float("nan"),
        "success_rate_window": float(np.mean(ok[lo:])) if n > lo else float("nan"),
        "success_rate_all": float(np.mean(ok)) if n else float("nan"),
        "mean_insertion_steps_first_100_successful": first,
        "mean_insertion_steps_last_100_trials": last,
        "insertion_time_improved": faster,
        "target": {"mean_final_evaluation": 0.95, "success_rate": 0.95, "insertion_time_improved": True},
        "met": window_ok and faster,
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
    parser.add_argument(
        "--variant",
        choices=sorted(VARIANTS),
        default=DEFAULT_VARIANT,
        help=f"learner/action interface (default {DEFAULT_VARIANT}; 'paper' = the faithful network)",
    )
    parser.add_argument(
        "--learning-rate", type=float, default=None, help="all three rates (default: the variant's)"
    )
    parser.add_argument(
        "--sigma-scale",
        type=float,
        default=None,
        help="exploration scale (default: the variant's; 1 = the paper's SRV unit)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0)."""
    from hil.cli import write_json_atomic

    variant = VARIANTS[args.variant]
    if args.learning_rate is not None:
        variant = dataclasses.replace(variant, learning_rate=args.learning_rate)
    if args.sigma_scale is not None:
        variant = dataclasses.replace(variant, sigma_scale=args.sigma_scale)
    t0 = time.monotonic()
    results = run_trials(args.seed, args.trials, progress=not args.quiet, variant=variant)
    summary = summarize(results, args.seed, time.monotonic() - t0)
    summary["variant"] = {"name": args.variant, **dataclasses.asdict(variant)}
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    if args.plots is not None:
        plot(results, args.plots / "peg_learning.png")
    print(
        f"peg-learning: {summary['trials']} trials in {summary['wall_time_s']:.0f} s; trials "
        f"{summary['window'][0]}-{summary['window'][1]}: "
        f"evaluation {summary['mean_final_evaluation_window']:.3f}, "
        f"success {summary['success_rate_window']:.3f}; insertion steps "
        f"{summary['mean_insertion_steps_first_100_successful']} (first 100 successful) -> "
        f"{summary['mean_insertion_steps_last_100_trials']} (last 100); target met: {summary['met']}",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="peg-learning", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
