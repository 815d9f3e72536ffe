"""``hil experiment beam-learning``: seed 000's ball-balancer results over several seeds.

For each seed, in lockstep from scratch: learn until the ball stays up for ``stop_when_balanced``
consecutive ticks (or ``max_failures``), recording the steps before each failure (Fig. 12). Then,
with what was learned, place the ball near an end of the beam and record 30 s of ball position and
velocity under the learned controller (Fig. 13). The summary holds ``seeds`` (which ran),
``failures_to_balance`` (one per seed, null for a seed that did not balance) and their ``median``,
and per seed the mean ticks of a failed trial and the longest run.

Seeds: ``--seeds 0-9`` or ``--seeds 1,4,7``; a bare ``--seeds N`` runs seeds S .. S+N-1 from
``--first-seed S`` (the summary's ``seeds`` lists them). They run on the executor seam
(:mod:`hil.experiments.executor`: ``--executor local[:JOBS]`` or ``ray[:ADDRESS]``), each finished
seed appended to ``--results`` (default: the summary's name with ``.jsonl``) as it completes;
``--resume`` runs only the seeds not there yet, and the summary is built from that file.
Seeds 0-9 are the tuning seeds and 10-19 the held-out ones, which report and never choose. The one
hyper-parameter chosen on learning results is the SRV actor's rate ``alpha = 1.0``: the fewest
failures over seeds 0-9 of the nominal rig (``deploy/beam-sim.toml``, against 0.5 and 0.2),
re-checked on seeds 0-9 of the mismatched rig (``deploy/beam-sim-mismatch.toml``) only. The
critic's rate 0.5, the discount 0.95 and the trace decays (critic 0.8, actor 0.9) are Barto,
Sutton & Anderson's (1983) values and the boxes are seed 000's 5 x 6 x 3 x 2; the filter's model
and noise are the nominal rig's, and its process noise and gate were not changed on any seed.

Baselines (``--baseline``) run the same rig, seeds, stop rule and recovery without learning:

* ``open-loop``: 0 V on every learner tick (the beam stays where the recovery left it);
* ``untrained``: the configured learner with its learning rates set to 0. For the SRV actor-critic
  this is command for command the open loop: the search width is s(q) = max(0, -q) and the
  untrained critic predicts q = 0 everywhere, so the initial actor (mean 0) never searches;
* ``search-only``: the actor's rate 0, the critic's as configured: the critic learns where failure
  comes and widens the SRV unit's search there as in learning, but the actor's means never move,
  so this is the learner's exploration without its learning;
* ``lqr``: a fixed model-based controller, u = -K x on the filtered state, K the discrete LQR gain
  of the model the filter assumes (``[filter] model_*``, so on the mismatched rig a wrong model).
  Seed 000 itself says that "control techniques exist that use the model and control the
  balancer successfully"; that one does here does not make the world easy for the learner, whose
  difficulty is to learn from "a minimal and delayed reinforcement", 0 until the ball hits an end.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import math
import statistics
import sys
from dataclasses import replace
from typing import Any, Literal

import numpy as np

from hil.config import (
    ASEACEConfig,
    BeamInitial,
    BulletBeamConfig,
    HilConfig,
    KalmanConfig,
    SimBackendConfig,
    SRVBoxesConfig,
    load_config,
)
from learners.base import Learner

FIG13_START_M = 0.18  # inside the outermost position box, 1 cm from the end bumper
FIG13_TICKS = 600  # 30 s at 50 ms
FIG13_COLUMNS = (
    "t",
    "recovering",
    "command_V",
    "truth.ball_position_m",
    "truth.ball_velocity_m_s",
    "est.0",
    "est.1",
    "raw.ball_position_m",
)


BASELINES = ("open-loop", "untrained", "search-only", "lqr")
"""Controllers that do not learn, for ``--baseline`` (see the module docstring)."""


class OpenLoop(Learner):
    """The open-loop baseline: action 0 (0 V) whatever the state, and nothing learned."""

    kind = "open-loop"

    def act(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(1)

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        return None

    def end_episode(self) -> None:
        return None

    def parameters(self) -> dict[str, np.ndarray]:
        return {}

    def hyperparameters(self) -> dict[str, Any]:
        return {}


class FixedGain(Learner):
    """A fixed linear state feedback, ``command = -gain . x`` volts, that learns nothing.

    Args:
        gain_V: the feedback gains, V per unit of each state variable (V/m, V s/m, V/rad, V s/rad).
        action_gain_V: the task's action gain (V per action unit): the action is the command over it.
    """

    kind = "fixed-gain"

    def __init__(self, gain_V: np.ndarray, action_gain_V: float) -> None:
        self.gain = np.asarray(gain_V, dtype=float) / action_gain_V

    def act(self, x: np.ndarray) -> np.ndarray:
        return np.array([-float(self.gain @ x)])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        return None

    def end_episode(self) -> None:
        return None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"gain": self.gain}

    def hyperparameters(self) -> dict[str, Any]:
        return {}


def lqr_gain(config: HilConfig) -> np.ndarray:
    """The discrete LQR gain K (u = -K x, V) on the beam model the filter assumes.

    Weights by Bryson's rule, fixed before any run: each state's weight is 1/x_max^2 with x_max the
    half-width of the learner's box range of that variable (the region the learner must keep the
    state in: 0.19 m, 0.3 m/s, 0.105 rad, 1 rad/s by default), and the command's 1/u_max^2 with
    u_max the supervisor's voltage limit. The Riccati equation is solved by iterating its
    recursion, which converges for this controllable pair.

    Raises:
        ValueError: if the config's filter section holds no beam model, or the recursion does not
            converge.
    """
    from hil.config import BoxesConfig, KalmanConfig
    from hil.core.filters import beam_model

    model = config.filter
    if not isinstance(model, KalmanConfig):
        raise ValueError(f"the lqr baseline needs a beam [filter] model, not {model.kind!r}")
    f, b = beam_model(
        model.model_motor_gain_rad_s_per_V, model.model_tau_s, model.model_g_m_s2, config.rig.period_s
    )
    # A learner without boxes (GARIC) is measured against the default boxes' ranges.
    boxes = getattr(config.learner, "boxes", None) or BoxesConfig()
    half = [(hi - lo) / 2.0 for lo, hi in boxes.ranges]
    q = np.diag([1.0 / h**2 for h in half])
    r = np.array([[1.0 / config.safety.voltage_limit_V**2]])  # type: ignore[union-attr]
    p = q.copy()
    for _ in range(100_000):
        bp = b.T @ p
        k = np.linalg.solve(r + bp @ b, bp @ f)
        nxt = q + f.T @ p @ (f - b @ k)
        if np.max(np.abs(nxt - p)) <= 1e-12 * np.max(np.abs(nxt)):
            return k[0]
        p = nxt
    raise ValueError("the LQR Riccati recursion did not converge")


def configure(
    config: HilConfig,
    filter_kind: Literal["kalman", "differencing"] | None,
    learner_kind: Literal["srv-boxes", "ase-ace"] | None,
    baseline: str | None = None,
) -> HilConfig:
    """Apply the experiment's overrides (estimator, learner kind, baseline) to a config.

    ``baseline`` ``untrained`` sets the learner's rates (``alpha``, ``beta``) to 0, ``search-only``
    its actor's (``alpha``); ``open-loop`` and ``lqr`` leave the config alone (:func:`run_seed`
    replaces the learner).

    Raises:
        ValueError: for a baseline not in :data:`BASELINES`, or ``untrained``/``search-only`` with a
            learner that has no rates ``alpha`` and ``beta`` (only the SRV actor-critic and ASE/ACE);
            for ``filter_kind`` with a filter that is not the beam's Kalman estimator, or
            ``learner_kind`` with a learner that has no boxes to keep.
    """
    if filter_kind is not None:
        if not isinstance(config.filter, KalmanConfig):
            raise ValueError(
                f"the filter override picks the beam's estimator (kalman or differencing), "
                f"which filter {config.filter.kind!r} is not"
            )
        config = replace(config, filter=replace(config.filter, kind=filter_kind))
    if learner_kind is not None and learner_kind != config.learner.kind:
        if not isinstance(config.learner, SRVBoxesConfig | ASEACEConfig):
            raise ValueError(
                f"the {learner_kind} learner takes over the boxes of srv-boxes or ase-ace, "
                f"which learner {config.learner.kind!r} does not have"
            )
        boxes = config.learner.boxes
        learner = SRVBoxesConfig(boxes=boxes) if learner_kind == "srv-boxes" else ASEACEConfig(boxes=boxes)
        config = replace(config, learner=learner)
    if baseline is not None and baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r} (known: {', '.join(BASELINES)})")
    if baseline in ("untrained", "search-only"):
        rated = config.learner
        if not isinstance(rated, SRVBoxesConfig | ASEACEConfig):
            raise ValueError(
                f"the {baseline} baseline zeroes the rates alpha and beta of srv-boxes or ase-ace, "
                f"which learner {rated.kind!r} does not have"
            )
        if baseline == "untrained":
            config = replace(config, learner=replace(rated, alpha=0.0, beta=0.0))
        else:
            config = replace(config, learner=replace(rated, alpha=0.0))
    return config


def run_seed(
    config: HilConfig, seed: int, stop_when_balanced: int, max_failures: int, baseline: str | None = None
) -> dict[str, Any]:
    """Learn from scratch with ``seed``; then record the Fig. 13 trace with what was learned.

    ``baseline`` ``open-loop`` runs :class:`OpenLoop` and ``lqr`` a :class:`FixedGain` with
    :func:`lqr_gain` in place of the config's learner (the other baselines are config changes,
    :func:`configure`).
    """
    from hil.experiments.lockstep import run_lockstep

    def fixed() -> Learner | None:
        if baseline == "open-loop":
            return OpenLoop()
        if baseline == "lqr":
            return FixedGain(lqr_gain(config), config.task.action_gain_V)
        return None

    fixed_controller = baseline in ("open-loop", "lqr")
    session, summary = run_lockstep(
        config,
        seed=seed,
        learner=fixed(),
        stop_when_balanced=stop_when_balanced,
        max_failures=max_failures,
    )
    # Fig. 13: the ball placed near an end, the learned controller (still learning on-line) in charge.
    if not isinstance(config.backend, SimBackendConfig | BulletBeamConfig):
        raise TypeError(
            f"Fig. 13 places the ball on a simulated beam, not on backend {config.backend.kind!r}"
        )
    placed = replace(
        config,
        backend=replace(config.backend, initial=BeamInitial(position_m=FIG13_START_M, position_spread_m=0.0)),
    )
    session13, fig13 = run_lockstep(
        placed,
        seed=seed,
        rig_seed=seed + 1_000_003,
        learner=fixed(),
        learner_state=None if fixed_controller else session.rig.learner.state_dict(),
        max_ticks=FIG13_TICKS,
        record_trace=True,
    )
    trace13 = {name: session13.trace_column(name) for name in FIG13_COLUMNS}
    trials = summary["episode_ticks"]
    return {
        "seed": seed,
        "failures": summary["failures"],
        "balanced": summary["balanced"],
        "ticks": summary["ticks"],
        "longest_run_ticks": summary["longest_run_ticks"],
        # Learner-controlled ticks of a trial that ended in a failure (recovery ticks excluded).
        "mean_trial_ticks": round(statistics.fmean(trials), 2) if trials else None,
        "final_run_ticks": summary["final_run_ticks"],
        "ticks_per_s": summary["ticks_per_s"],
        "wall_s": summary["wall_s"],
        "episode_ticks": summary["episode_ticks"],
        "safety": summary["safety"],
        "fig13": {"failures": fig13["failures"], "trace": trace13},
        "after_learning": _quality(trace13),
    }


def _quality(trace: dict[str, list[float]]) -> dict[str, float]:
    """How well the learned controller balances (Fig. 13 run, learner in charge): RMS true ball
    position and velocity, mean |command| and mean |change of command| per tick."""
    keep = [i for i, r in enumerate(trace["recovering"]) if r == 0.0]
    if len(keep) < 2:
        return {}
    n = len(keep)
    x = [trace["truth.ball_position_m"][i] for i in keep]
    v = [trace["truth.ball_velocity_m_s"][i] for i in keep]
    commands = [trace["command_V"][i] for i in keep]
    return {
        "ticks": n,
        "rms_position_m": round(math.sqrt(sum(e * e for e in x) / n), 5),
        "rms_velocity_m_s": round(math.sqrt(sum(e * e for e in v) / n), 5),
        "mean_abs_command_V": round(sum(abs(c) for c in commands) / n, 4),
        "mean_abs_command_step_V": round(
            sum(abs(b - a) for a, b in itertools.pairwise(commands)) / (n - 1), 4
        ),
    }


def cmd_beam_learning(args: argparse.Namespace) -> int:
    """Run the experiment from parsed CLI arguments; see the module docstring.

    Raises:
        ConfigError: if the config is invalid, or its learner cannot run the chosen baseline.
    """
    from hil.common.errors import ConfigError
    from hil.common.files import write_json_atomic

    baseline = getattr(args, "baseline", None)
    loaded = load_config(args.config)
    try:
        config = configure(loaded, args.filter, args.learner, baseline)
    except ValueError as exc:  # an override or baseline this config cannot take: a usage error, exit 2
        bad_filter = args.filter is not None and not isinstance(loaded.filter, KalmanConfig)
        raise ConfigError(args.config, "filter.kind" if bad_filter else "learner.kind", str(exc)) from exc
    from hil.experiments.executor import (
        Unit,
        file_sha256,
        options_digest,
        parse_seeds,
        run_units,
        seam_from_args,
    )

    seeds = parse_seeds(str(args.seeds), args.first_seed)
    spec, results_path = seam_from_args(args, "beam-learning", args.summary, args.jobs)
    quiet = args.quiet
    controller = config.learner.kind if baseline is None else f"{baseline} baseline ({config.learner.kind})"
    if not quiet:
        print(
            f"beam-learning: seeds {_span(seeds)}, {controller}, filter {config.filter.kind}, "
            f"{spec.describe()}; results {results_path}",
            file=sys.stderr,
        )
    # What a seed's result depends on besides the seed: the configured rig (overrides applied) and
    # the stop rule. A results file of other options is refused on --resume.
    options = {
        "config": str(args.config),
        "config_sha256": file_sha256(args.config),
        "configured": options_digest(dataclasses.asdict(config)),
        "baseline": baseline,
        "stop_when_balanced": args.stop_when_balanced,
        "max_failures": args.max_failures,
    }
    units = [
        Unit(
            str(seed),
            seed,
            functools.partial(run_seed, config, seed, args.stop_when_balanced, args.max_failures, baseline),
        )
        for seed in seeds
    ]

    def line(_key: str, r: dict[str, Any]) -> str:
        verdict = "balanced" if r["balanced"] else "NOT balanced"
        return (
            f"{verdict} after {r['failures']} failures ({r['ticks']} ticks, {r['ticks_per_s']:.0f} ticks/s)"
        )

    finished = run_units(
        "beam-learning",
        units,
        options,
        executor=spec,
        results=results_path,
        resume=args.resume,
        quiet=quiet,
        metric=lambda r: float(r["failures"]) if r["balanced"] else math.inf,
        metric_name="failures to balance",
        describe=line,
    )
    if not finished.results:
        print(f"beam-learning: no seed finished: {finished.error_line()}", file=sys.stderr)
        return 1
    seeds = [s for s in seeds if str(s) in finished.results]
    results = {s: finished.results[str(s)] for s in seeds}
    ordered = [results[s] for s in seeds]
    failures_to_balance = [r["failures"] if r["balanced"] else None for r in ordered]
    balanced = [f for f in failures_to_balance if f is not None]
    # A seed that never balanced counts as needing more than max_failures: the median stays honest.
    ranked = [f if f is not None else math.inf for f in failures_to_balance]
    median = statistics.median(ranked) if ranked else math.nan
    trial_means = [r["mean_trial_ticks"] for r in ordered if r["mean_trial_ticks"] is not None]
    summary = {
        "experiment": "beam-learning",
        "config": str(args.config),
        "learner": config.learner.kind,
        "baseline": baseline,
        "filter": config.filter.kind,
        "seeds": seeds,
        "stop_when_balanced": args.stop_when_balanced,
        "max_failures": args.max_failures,
        "failures_to_balance": failures_to_balance,
        "balanced_seeds": len(balanced),
        "median": median if math.isfinite(median) else None,
        "median_note": None
        if math.isfinite(median)
        else f"more than half the seeds did not balance in {args.max_failures}",
        "failures_median": statistics.median(r["failures"] for r in ordered),
        "mean_trial_ticks_median": statistics.median(trial_means) if trial_means else None,
        "longest_run_ticks_median": statistics.median(r["longest_run_ticks"] for r in ordered),
        "per_seed": [{k: v for k, v in r.items() if k not in ("fig13", "episode_ticks")} for r in ordered],
        "after_learning_median": {
            key: statistics.median(r["after_learning"][key] for r in ordered if r["after_learning"])
            for key in ("rms_position_m", "rms_velocity_m_s", "mean_abs_command_V", "mean_abs_command_step_V")
        }
        if any(r["after_learning"] for r in ordered)
        else {},
        "episode_ticks": {str(r["seed"]): r["episode_ticks"] for r in ordered},
    }
    if finished.errors:  # the seeds that raised, by key (the others are above)
        summary["errors"] = finished.errors
    write_json_atomic(args.summary, summary)
    if args.plots is not None:
        from hil.experiments.plots import plot_fig12, plot_fig13

        args.plots.mkdir(parents=True, exist_ok=True)
        title = f"{controller}, {config.filter.kind}"
        plot_fig12(
            {r["seed"]: r["episode_ticks"] for r in ordered},
            args.plots / "fig12.png",
            title,
            final_runs={r["seed"]: r["final_run_ticks"] for r in ordered},
        )
        plot_fig13(
            ordered[0]["fig13"]["trace"], args.plots / "fig13.png", f"{title}, seed {ordered[0]['seed']}"
        )
    if not quiet:
        shown = "n/a" if summary["median"] is None else f"{summary['median']:g}"
        plots = f"; plots in {args.plots}" if args.plots else ""
        print(
            f"beam-learning: {len(balanced)}/{len(seeds)} seeds balanced; "
            f"median failures to balance {shown}; summary {args.summary}{plots}",
            file=sys.stderr,
        )
    return finished.exit_code("beam-learning")


def _span(seeds: list[int]) -> str:
    """``0..9`` for a run of consecutive seeds, else the list."""
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}..{seeds[-1]}"
    return ",".join(map(str, seeds))
