"""``hil experiment beam-learning``: seed 000's ball-balancer results over several seeds.

For each seed, in lockstep from scratch: learn until the ball stays up for ``stop_when_balanced``
consecutive ticks (or ``max_failures``), recording the steps before each failure (Fig. 12). Then,
with what was learned, place the ball near an end of the beam and record 30 s of ball position and
velocity under the learned controller (Fig. 13). The summary holds ``failures_to_balance`` (one
per seed, null for a seed that did not balance) and their ``median``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from typing import Any

from hil.config import ASEACEConfig, BeamInitial, HilConfig, SRVBoxesConfig, load_config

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


def configure(config: HilConfig, filter_kind: str | None, learner_kind: str | None) -> HilConfig:
    """Apply the experiment's overrides (estimator and learner kind) to a config."""
    if filter_kind is not None:
        config = replace(config, filter=replace(config.filter, kind=filter_kind))
    if learner_kind is not None and learner_kind != config.learner.kind:
        boxes = config.learner.boxes
        learner = SRVBoxesConfig(boxes=boxes) if learner_kind == "srv-boxes" else ASEACEConfig(boxes=boxes)
        config = replace(config, learner=learner)
    return config


def run_seed(config: HilConfig, seed: int, stop_when_balanced: int, max_failures: int) -> dict[str, Any]:
    """Learn from scratch with ``seed``; then record the Fig. 13 trace with what was learned."""
    from hil.experiments.lockstep import run_lockstep

    session, summary = run_lockstep(
        config, seed=seed, stop_when_balanced=stop_when_balanced, max_failures=max_failures
    )
    # Fig. 13: the ball placed near an end, the learned controller (still learning on-line) in charge.
    placed = replace(
        config,
        backend=replace(config.backend, initial=BeamInitial(position_m=FIG13_START_M, position_spread_m=0.0)),
    )
    session13, fig13 = run_lockstep(
        placed,
        seed=seed,
        rig_seed=seed + 1_000_003,
        learner_state=session.rig.learner.state_dict(),
        max_ticks=FIG13_TICKS,
        record_trace=True,
    )
    trace13 = {name: session13.trace_column(name) for name in FIG13_COLUMNS}
    return {
        "seed": seed,
        "failures": summary["failures"],
        "balanced": summary["balanced"],
        "ticks": summary["ticks"],
        "longest_run_ticks": summary["longest_run_ticks"],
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
    """Run the experiment from parsed CLI arguments; see the module docstring."""
    from hil.cli import write_json_atomic

    config = configure(load_config(args.config), args.filter, args.learner)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    quiet = args.quiet
    results: dict[int, dict[str, Any]] = {}
    if not quiet:
        print(
            f"beam-learning: {len(seeds)} seeds, learner {config.learner.kind}, filter {config.filter.kind}, "
            f"{args.jobs} jobs",
            file=sys.stderr,
        )
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {
            pool.submit(run_seed, config, seed, args.stop_when_balanced, args.max_failures): seed
            for seed in seeds
        }
        for future in as_completed(futures):
            r = future.result()
            results[r["seed"]] = r
            if not quiet:
                verdict = "balanced" if r["balanced"] else "NOT balanced"
                print(
                    f"  seed {r['seed']:>3}: {verdict} after {r['failures']} failures "
                    f"({r['ticks']} ticks, {r['ticks_per_s']:.0f} ticks/s)",
                    file=sys.stderr,
                )
    ordered = [results[s] for s in seeds]
    failures_to_balance = [r["failures"] if r["balanced"] else None for r in ordered]
    balanced = [f for f in failures_to_balance if f is not None]
    # A seed that never balanced counts as needing more than max_failures: the median stays honest.
    ranked = [f if f is not None else math.inf for f in failures_to_balance]
    median = statistics.median(ranked) if ranked else math.nan
    summary = {
        "experiment": "beam-learning",
        "config": str(args.config),
        "learner": config.learner.kind,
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
        "per_seed": [{k: v for k, v in r.items() if k not in ("fig13", "episode_ticks")} for r in ordered],
        "after_learning_median": {
            key: statistics.median(r["after_learning"][key] for r in ordered if r["after_learning"])
            for key in ("rms_position_m", "rms_velocity_m_s", "mean_abs_command_V", "mean_abs_command_step_V")
        }
        if any(r["after_learning"] for r in ordered)
        else {},
        "episode_ticks": {str(r["seed"]): r["episode_ticks"] for r in ordered},
    }
    write_json_atomic(args.summary, summary)
    if args.plots is not None:
        from hil.experiments.plots import plot_fig12, plot_fig13

        args.plots.mkdir(parents=True, exist_ok=True)
        title = f"{config.learner.kind}, {config.filter.kind}"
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
    return 0
