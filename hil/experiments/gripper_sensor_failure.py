"""``hil experiment gripper-sensor-failure``: seed 001 section 8.2 (Figs. 9-12) in simulation.

1. The teacher (``hil.teacher``) records 15 good trials, ~8200 samples; back-propagation trains the
   neurofuzzy rules on them (section 4).
2. Supervised: those rules as a fixed controller, in normal operation and with the force-sensor
   failure (+0.2 N) from 5.5 s (Fig. 9); also over the same interactions as RL, with
   (``supervised``) and without (``supervised_normal``) the failure.
3. RL: GARIC seeded with the supervised rules, run as a series of ~6 s interactions, the failure at
   5.5 s of the first and from then on; what was learned carries from one interaction to the next
   (Fig. 10).
4. Hybrid: the same with the background SLN (Fig. 11).
5. Drops per interaction over ``--tests`` tests for RL and hybrid (Fig. 12).

Drops and crushes are counted from the simulator's truth (the experimenter sees the can fall); the
controllers only ever see the sensors.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from dataclasses import replace
from typing import Any

import numpy as np

from hil.config import GARICConfig, HilConfig, load_config
from learners.base import Learner

FAILURE_AT_S = 5.5
FAILURE_OFFSET_MN = 200.0
TEST_MASSES_G = (35.0, 40.0)
TRACE_COLUMNS = ("t", "command_V", "raw.slip_mm_s", "raw.force_mN", "truth.grip_force_mN", "truth.dropped")


def supervised_rules(config: HilConfig, seed: int, max_epochs: int = 60, trials: int = 15) -> dict[str, Any]:
    """Record the teacher's dataset and train the rules by back-propagation (section 4)."""
    from hil.teacher import record_dataset
    from learners.fuzzy import NeurofuzzyNetwork, train_supervised

    dataset = record_dataset(config, seed=seed, trials=trials)
    f = config.learner.fuzzy if isinstance(config.learner, GARICConfig) else GARICConfig().fuzzy
    net = NeurofuzzyNetwork(
        f.slip_centres_mm_s,
        f.force_centres_mN,
        f.output_centres_V,
        output_width=f.output_width_V,
        rng=np.random.default_rng(seed),
    )
    result = train_supervised(
        net, dataset.inputs, dataset.targets, rng=np.random.default_rng(seed + 1), max_epochs=max_epochs
    )
    return {"net": net, "dataset": dataset, "train": result}


def _count_rises(values: list[float]) -> int:
    return sum(1 for a, b in itertools.pairwise(values) if b > 0.5 >= a)


def run_interaction(
    config: HilConfig,
    learner: Learner,
    *,
    seed: int,
    duration_s: float,
    failure_from_s: float | None,
    keep_trace: bool = False,
) -> dict[str, Any]:
    """One interaction: the can placed between the open fingers, the experimenter's script, the
    learner in charge (it keeps what it learned). Returns drops, crushes and optionally a trace."""
    from hil.experiments.lockstep import run_lockstep

    # Seed 001 section 8: "experiments were carried out with a range of weights in the metal can,
    # different from the ones used in collecting the labeled training data": each interaction
    # starts with 35 or 40 g in the can (the teacher's trials start empty).
    extra_g = float(np.random.default_rng(seed).choice(TEST_MASSES_G))
    backend = replace(
        config.backend,
        force_offset_mN=FAILURE_OFFSET_MN if failure_from_s is not None else 0.0,
        force_offset_from_s=failure_from_s if failure_from_s is not None else float("inf"),
        disturbance=replace(config.backend.disturbance, seed=seed),
        initial=replace(config.backend.initial, extra_mass_g=extra_g),
    )
    learner.end_episode()  # a new interaction starts in GARIC's start state
    session, summary = run_lockstep(
        replace(config, backend=backend),
        seed=seed,
        learner=learner,
        duration_s=duration_s,
        record_trace=True,
        close_learner=False,
    )
    out: dict[str, Any] = {
        "drops": _count_rises(session.trace_column("truth.dropped")),
        "crushes": _count_rises(session.trace_column("truth.crushing")),
        "failures_seen": summary["failures"],
        "compute_p99_us": summary["loop"]["compute_us"]["p99"],
    }
    if keep_trace:
        out["trace"] = {name: session.trace_column(name) for name in TRACE_COLUMNS}
    return out


def _learner(config: HilConfig, kind: str, rules: dict[str, Any], seed: int) -> Learner:
    """The supervised rules as a fixed controller, or GARIC / the hybrid seeded with them (the
    paper seeds both on-line learners with the rules of its condition (i))."""
    from learners.fuzzy import NeurofuzzyController
    from learners.garic import GARIC
    from learners.hybrid import Hybrid

    if kind == "supervised":
        return NeurofuzzyController(rules["net"].copy())
    base = config.learner if isinstance(config.learner, GARICConfig) else GARICConfig()
    rates = {k: getattr(base, k) for k in ("eta", "momentum", "beta1", "beta2", "gamma")}
    rng = np.random.default_rng(seed)
    if kind == "hybrid":
        ds = rules["dataset"]
        # Retraining is capped at 10 epochs here (~1 s in the worker) to keep 10 tests short; a
        # daemon's default is 50 (the paper's retraining took 5-10 s).
        return Hybrid(
            rules["net"].copy(),
            rng,
            dataset=(ds.inputs, ds.targets),
            max_epochs=10,
            deterministic=True,
            **rates,
        )
    return GARIC(rules["net"].copy(), rng, **rates)


def run_test(
    config: HilConfig,
    kind: str,
    rules: dict[str, Any],
    *,
    test: int,
    interactions: int,
    interaction_s: float,
    failure: bool = True,
    keep_traces: bool = False,
) -> list[dict[str, Any]]:
    """One test: ``interactions`` interactions, the failure from 5.5 s of the first (or none)."""
    learner = _learner(config, kind, rules, seed=10_000 + test)
    results = []
    try:
        for i in range(interactions):
            results.append(
                run_interaction(
                    config,
                    learner,
                    seed=test * 100 + i,
                    duration_s=interaction_s,
                    failure_from_s=(FAILURE_AT_S if i == 0 else 0.0) if failure else None,
                    keep_trace=keep_traces and i in (0, 1, 5),
                )
            )
    finally:
        learner.close()
    return results


def interactions_to_adapt(drops: list[int]) -> int:
    """Interactions after the failure's (the first) that still had drops: 0 when every drop was
    in the first, k when the k-th interaction after it was the last with a drop."""
    return max((i for i, d in enumerate(drops) if d > 0), default=0)


def cmd_gripper_sensor_failure(args: argparse.Namespace) -> int:
    """Run the experiment from parsed CLI arguments; see the module docstring."""
    from hil.cli import write_json_atomic

    config = load_config(args.config)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    say(f"gripper-sensor-failure: teacher and supervised training (seed {args.seed})")
    rules = supervised_rules(config, args.seed)
    train = rules["train"]
    say(
        f"  dataset {len(rules['dataset'].targets)} samples from {rules['dataset'].trials_kept} good trials; "
        f"back-propagation {train.epochs} epochs, criterion {train.mse_history[-1]:.4f} "
        f"({'met' if train.converged else 'not met'})"
    )
    long_s = 2 * args.interaction_s
    normal = run_interaction(
        config, _learner(config, "supervised", rules, 0), seed=args.seed, duration_s=long_s,
        failure_from_s=None, keep_trace=True,
    )  # fmt: skip
    failed = run_interaction(
        config, _learner(config, "supervised", rules, 0), seed=args.seed, duration_s=long_s,
        failure_from_s=FAILURE_AT_S, keep_trace=True,
    )  # fmt: skip
    say(f"  supervised: {normal['drops']} drops in normal operation, {failed['drops']} with the failure")
    per_mode: dict[str, list[list[dict[str, Any]]]] = {}
    learner_of = {
        "supervised_normal": "supervised",
        "supervised": "supervised",
        "rl": "garic",
        "hybrid": "hybrid",
    }
    for kind, learner_kind in learner_of.items():
        runs = []
        for test in range(args.tests):
            runs.append(
                run_test(
                    config,
                    learner_kind,
                    rules,
                    test=args.seed * 1000 + test,
                    interactions=args.interactions,
                    interaction_s=args.interaction_s,
                    failure=kind != "supervised_normal",
                    keep_traces=test == 0,
                )
            )
            say(f"  {kind:>10} test {test}: drops per interaction {[r['drops'] for r in runs[-1]]}")
        per_mode[kind] = runs
    drops = {k: [[r["drops"] for r in test] for test in v] for k, v in per_mode.items()}
    crushes = {k: [[r["crushes"] for r in test] for test in v] for k, v in per_mode.items()}
    summary = {
        "experiment": "gripper-sensor-failure",
        "seed": args.seed,
        "tests": args.tests,
        "interactions": args.interactions,
        "interaction_s": args.interaction_s,
        "failure": {"offset_mN": FAILURE_OFFSET_MN, "from_s_of_first_interaction": FAILURE_AT_S},
        "teacher": {
            "samples": len(rules["dataset"].targets),
            "trials_run": rules["dataset"].trials_run,
            "trials_kept": rules["dataset"].trials_kept,
            "epochs": train.epochs,
            "criterion": train.mse_history[-1] if train.mse_history else None,
            "converged": train.converged,
        },
        "supervised_single": {"normal_drops": normal["drops"], "failure_drops": failed["drops"]},
        "drops": {k: [sum(col) for col in zip(*v, strict=True)] for k, v in drops.items()},
        "drops_per_test": drops,
        "total_drops": {k: int(sum(map(sum, v))) for k, v in drops.items()},
        "crushes": {k: int(sum(map(sum, v))) for k, v in crushes.items()},
        "interactions_to_adapt": {k: [interactions_to_adapt(t) for t in drops[k]] for k in ("rl", "hybrid")},
        "adapted_within_6": {
            k: sum(1 for t in drops[k] if interactions_to_adapt(t) <= 6) for k in ("rl", "hybrid")
        },
    }
    summary["interactions_to_adapt_median"] = {
        k: statistics.median(v) for k, v in summary["interactions_to_adapt"].items()
    }
    write_json_atomic(args.summary, summary)
    if args.plots is not None:
        from hil.experiments.gripper_plots import plot_all

        args.plots.mkdir(parents=True, exist_ok=True)
        plot_all(args.plots, normal, failed, per_mode, summary)
    say(
        f"gripper-sensor-failure: total drops {summary['total_drops']}, crushes {summary['crushes']}, "
        f"interactions to adapt (median) {summary['interactions_to_adapt_median']}; summary {args.summary}"
    )
    return 0
