"""``hil experiment gripper-sensor-failure``: seed 001 section 8.2 (Figs. 9-12) in simulation.

1. The teacher (:mod:`hil.experiments.teacher`) records 15 good trials (``--teacher-trials``), ~8200
   samples; back-propagation trains the neurofuzzy rules on them (section 4), for at most 60 epochs
   (``--max-epochs``).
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

``--teacher minimum-force`` records the demonstrations with the operator who eases off to incipient
slip (:class:`hil.experiments.teacher.TeacherPolicy`); run it in the rubber-pad world
(``--config deploy/gripper-sim-rubber.toml``). Every parameter of that world was fixed before any
failure run, each from the paper, a handbook-level estimate or normal operation (the teacher's
trials kept, pulls the teacher survives), never from the failure: docs/gripper-world.md lists which
criterion fixed each, and the result measured in it.

``--seeds A-B`` runs all of it for each seed (teacher, rules, tests, learners) and reports each seed
and the medians over them; the figures come from the first seed. ``--offsets 0,100,...`` adds a
sweep: the supervised rules over the same tests with each force offset (mN) from 5.5 s of the
first interaction. The seeds run on the executor seam (:mod:`hil.experiments.executor`,
``--executor local[:JOBS]`` or ``ray[:ADDRESS]``; one process by default): each finished seed is
appended to ``--results`` (default: the summary's name with ``.jsonl``) at once, and ``--resume``
runs only the seeds not there (same options, config and code).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import statistics
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import GARICConfig, GripperSimConfig, HilConfig, load_config
from learners.base import Learner

FAILURE_AT_S = 5.5
FAILURE_OFFSET_MN = 200.0
TEST_MASSES_G = (35.0, 40.0)
TRACE_COLUMNS = ("t", "command_V", "raw.slip_mm_s", "raw.force_mN", "truth.grip_force_mN", "truth.dropped")


def supervised_rules(
    config: HilConfig, seed: int, max_epochs: int = 60, trials: int = 15, teacher: str = "band"
) -> dict[str, Any]:
    """Record the teacher's dataset (``teacher``: a :data:`hil.experiments.teacher.TEACHER_KINDS` policy) and
    train the rules by back-propagation (section 4).

    Raises:
        RuntimeError: if the teacher does not keep ``trials`` good trials out of 60.
    """
    from hil.core import numerics
    from hil.experiments.teacher import TeacherPolicy, record_dataset
    from learners.fuzzy import NeurofuzzyNetwork, train_supervised

    dataset = record_dataset(config, seed=seed, trials=trials, policy=TeacherPolicy(kind=teacher))
    f = config.learner.fuzzy if isinstance(config.learner, GARICConfig) else GARICConfig().fuzzy
    net = NeurofuzzyNetwork(
        f.slip_centres_mm_s,
        f.force_centres_mN,
        f.output_centres_V,
        output_width=f.output_width_V,
        rng=np.random.default_rng(seed),
        fast=numerics.fast(),  # the training's kernels (and the supervised controller's, its copies)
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
    offset_mN: float = FAILURE_OFFSET_MN,
) -> dict[str, Any]:
    """One interaction: the can placed between the open fingers, the experimenter's script, the
    learner in charge (it keeps what it learned). The force reading is ``offset_mN`` high from
    ``failure_from_s`` (trial time, s; None: never). Returns drops, crushes and optionally a trace."""
    from hil.experiments.lockstep import run_lockstep

    # Seed 001 section 8: "experiments were carried out with a range of weights in the metal can,
    # different from the ones used in collecting the labeled training data": each interaction
    # starts with 35 or 40 g in the can (the teacher's trials start empty).
    extra_g = float(np.random.default_rng(seed).choice(TEST_MASSES_G))
    sim = config.backend
    if not isinstance(sim, GripperSimConfig):  # the force offset is the simulated gripper's
        raise TypeError(f"the force-sensor failure needs the simulated gripper, not backend {sim.kind!r}")
    backend = replace(
        sim,
        force_offset_mN=offset_mN if failure_from_s is not None else 0.0,
        force_offset_from_s=failure_from_s if failure_from_s is not None else float("inf"),
        disturbance=replace(sim.disturbance, seed=seed),
        initial=replace(sim.initial, extra_mass_g=extra_g),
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
    from hil.core import numerics
    from learners.fuzzy import NeurofuzzyController
    from learners.garic import GARIC
    from learners.hybrid import Hybrid

    if kind == "supervised":
        return NeurofuzzyController(rules["net"].copy())
    base = config.learner if isinstance(config.learner, GARICConfig) else GARICConfig()
    rates = {k: getattr(base, k) for k in ("eta", "momentum", "beta1", "beta2", "gamma", "asn_update")}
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
            fast=numerics.fast(),
            **rates,
        )
    return GARIC(rules["net"].copy(), rng, fast=numerics.fast(), **rates)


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
    offset_mN: float = FAILURE_OFFSET_MN,
) -> list[dict[str, Any]]:
    """One test: ``interactions`` interactions, the failure (``offset_mN``) from 5.5 s of the
    first (or none)."""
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
                    offset_mN=offset_mN,
                )
            )
    finally:
        learner.close()
    return results


def interactions_to_adapt(drops: list[int]) -> int:
    """Interactions after the failure's (the first) that still had drops: 0 when every drop was
    in the first, k when the k-th interaction after it was the last with a drop."""
    return max((i for i, d in enumerate(drops) if d > 0), default=0)


# The modules whose code makes a seed's numbers: a part made by other code is not reused.
_RESULT_MODULES = (
    "sim_backends.gripper",
    "sim_backends.gripper_sensors",
    "hil.config.gripper",
    "hil.experiments.teacher",
    "hil.core.tasks.gripper",
    "learners.fuzzy",
    "learners.garic_kernels",
    "learners.garic",
    "learners.hybrid",
    "hil.experiments.gripper_sensor_failure",
)


def parse_seeds(text: str) -> list[int]:
    """``"10-19"`` -> 10..19, ``"3"`` -> [3], ``"1,4,7"`` -> [1, 4, 7] (a bare number is one seed here).

    Raises:
        ValueError: for anything else (negative, empty, reversed, more than 1000 seeds).
    """
    from hil.experiments.executor import SeamError
    from hil.experiments.executor import parse_seeds as parse

    try:
        return parse(text, bare="seed")
    except SeamError as exc:
        raise ValueError(str(exc).removeprefix("--seeds: ")) from None


def parse_offsets(text: str) -> list[float]:
    """``"0,100,200"`` -> [0.0, 100.0, 200.0] (mN, each within the sensor's +-2500 mN).

    Raises:
        ValueError: for a value that is not a finite number in range, or more than 50 of them.
    """
    out = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise ValueError(
                f"offsets must be numbers in mN separated by commas, got {part.strip()!r}"
            ) from None
        if not -2500.0 <= value <= 2500.0:
            raise ValueError(f"offset {value!r} mN is outside -2500..2500")
        out.append(value)
    if not 1 <= len(out) <= 50:
        raise ValueError("give 1 to 50 offsets")
    return out


def run_seed(
    config: HilConfig,
    seed: int,
    *,
    tests: int,
    interactions: int,
    interaction_s: float,
    offsets: list[float],
    keep_traces: bool,
    say: Callable[..., None] | None = None,
    teacher: str = "band",
    teacher_trials: int = 15,
    max_epochs: int = 60,
) -> dict[str, Any]:
    """Everything of the experiment for one seed: teacher (``teacher_trials`` good trials) and
    rules (at most ``max_epochs`` epochs), the supervised controller alone, the four modes over
    ``tests`` tests, the offset sweep. Returns the seed's summary (with the traces the figures need
    under ``"traces"`` if ``keep_traces``). ``say`` gets the seed's progress lines (None: stderr)."""
    say = say or _stderr
    say(f"gripper-sensor-failure: seed {seed}: teacher ({teacher}) and supervised training")
    rules = supervised_rules(config, seed, max_epochs=max_epochs, trials=teacher_trials, teacher=teacher)
    train = rules["train"]
    say(
        f"  dataset {len(rules['dataset'].targets)} samples from {rules['dataset'].trials_kept} good trials; "
        f"back-propagation {train.epochs} epochs, criterion {train.mse_history[-1]:.4f} "
        f"({'met' if train.converged else 'not met'})"
    )
    long_s = 2 * interaction_s
    normal = run_interaction(
        config, _learner(config, "supervised", rules, 0), seed=seed, duration_s=long_s,
        failure_from_s=None, keep_trace=keep_traces,
    )  # fmt: skip
    failed = run_interaction(
        config, _learner(config, "supervised", rules, 0), seed=seed, duration_s=long_s,
        failure_from_s=FAILURE_AT_S, keep_trace=keep_traces,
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
        for test in range(tests):
            runs.append(
                run_test(
                    config,
                    learner_kind,
                    rules,
                    test=seed * 1000 + test,
                    interactions=interactions,
                    interaction_s=interaction_s,
                    failure=kind != "supervised_normal",
                    keep_traces=keep_traces and test == 0,
                )
            )
            say(f"  {kind:>10} test {test}: drops per interaction {[r['drops'] for r in runs[-1]]}")
        per_mode[kind] = runs
    drops = {k: [[r["drops"] for r in test] for test in v] for k, v in per_mode.items()}
    # The supervised rules on these same tests have run already without the offset and with the
    # paper's (they are a fixed controller on seeded rigs): the sweep reuses those two totals.
    ran = {0.0: "supervised_normal", FAILURE_OFFSET_MN: "supervised"}
    sweep: dict[str, int] = {}
    for offset in offsets:
        if offset in ran:
            total = int(sum(map(sum, drops[ran[offset]])))
        else:
            total = 0
            for test in range(tests):
                runs_ = run_test(
                    config,
                    "supervised",
                    rules,
                    test=seed * 1000 + test,
                    interactions=interactions,
                    interaction_s=interaction_s,
                    offset_mN=offset,
                )
                total += sum(r["drops"] for r in runs_)
        sweep[f"{offset:g}"] = total
        say(f"  supervised with a {offset:g} mN offset: {total} drops over {tests} tests")
    crushes = {k: [[r["crushes"] for r in test] for test in v] for k, v in per_mode.items()}
    summary: dict[str, Any] = {
        "seed": seed,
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
        "offset_sweep_supervised_drops": sweep,
        "compute_p99_us_max": {
            k: max(r["compute_p99_us"] for test in v for r in test) for k, v in per_mode.items()
        },
    }
    summary["interactions_to_adapt_median"] = {
        k: statistics.median(v) for k, v in summary["interactions_to_adapt"].items()
    }
    if keep_traces:
        summary["traces"] = {
            "normal": normal["trace"],
            "failed": failed["trace"],
            "per_mode_first_test": {k: [r.get("trace") for r in v[0]] for k, v in per_mode.items() if v},
        }
    return summary


def medians(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Across seeds: the median total drops per mode, tests adapted within 6 interactions, the
    seeds on which the supervised controller dropped the can with and without the failure, and the
    sweep's median drops per offset."""
    rows = [per_seed[s] for s in sorted(per_seed)]
    modes = rows[0]["total_drops"].keys()
    out: dict[str, Any] = {
        "total_drops": {m: statistics.median(r["total_drops"][m] for r in rows) for m in modes},
        "adapted_within_6": {
            m: statistics.median(r["adapted_within_6"][m] for r in rows) for m in ("rl", "hybrid")
        },
        "seeds_supervised_drops_with_failure": [
            r["seed"] for r in rows if r["total_drops"].get("supervised", 0) > 0
        ],
        "seeds_supervised_drops_normal": [
            r["seed"] for r in rows if r["total_drops"].get("supervised_normal", 0) > 0
        ],
    }
    offsets = rows[0]["offset_sweep_supervised_drops"].keys()
    out["offset_sweep_supervised_drops"] = {
        o: statistics.median(r["offset_sweep_supervised_drops"][o] for r in rows) for o in offsets
    }
    return out


def _stderr(*parts: Any) -> None:
    print(*parts, file=sys.stderr)


def _silent(*parts: Any) -> None:
    return None


def cmd_gripper_sensor_failure(args: argparse.Namespace) -> int:
    """Run the experiment from parsed CLI arguments (see the module docstring); returns the exit
    code: 0, 1 if a seed raised (the others are in the summary), or 2 for bad ``--seeds`` /
    ``--offsets``.

    Raises:
        SeamError: for a bad ``--executor``, or ``--resume`` on another run's results.
    """
    from hil.common.files import write_json_atomic
    from hil.experiments.executor import Unit, file_sha256, run_units, seam_from_args
    from hil.experiments.parts import source_digest

    try:
        seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
        offsets = parse_offsets(args.offsets) if args.offsets else []
    except ValueError as exc:
        print(f"gripper-sensor-failure: {exc}", file=sys.stderr)
        return 2
    config = load_config(args.config)
    say = _silent if args.quiet else _stderr
    spec, results_path = seam_from_args(
        args, "gripper-sensor-failure", args.summary, getattr(args, "jobs", 1)
    )
    options = {
        "tests": args.tests,
        "interactions": args.interactions,
        "interaction_s": args.interaction_s,
        "offsets": offsets,
        "teacher": args.teacher,
        "teacher_trials": args.teacher_trials,
        "max_epochs": args.max_epochs,
        "config_sha256": file_sha256(Path(args.config)),
        "code": source_digest(*_RESULT_MODULES),
    }
    # A seed's own lines only where they cannot interleave with another's: one local process.
    detail = say if spec.kind == "local" and spec.jobs == 1 else _silent
    units = [
        Unit(
            str(seed),
            seed,
            functools.partial(
                run_seed,
                config,
                seed,
                tests=args.tests,
                interactions=args.interactions,
                interaction_s=args.interaction_s,
                offsets=offsets,
                keep_traces=True,  # every seed's: which one is first is the run's choice, not the seed's
                say=detail,
                teacher=args.teacher,
                teacher_trials=args.teacher_trials,
                max_epochs=args.max_epochs,
            ),
        )
        for seed in seeds
    ]
    finished = run_units(
        "gripper-sensor-failure",
        units,
        options,
        executor=spec,
        results=results_path,
        resume=args.resume,
        quiet=args.quiet,
        metric=lambda r: float(sum(r["total_drops"].values())),
        metric_name="total drops",
        describe=lambda _k, r: (
            f"total drops {r['total_drops']}, tests adapted within 6 interactions {r['adapted_within_6']}"
        ),
    )
    if not finished.results:
        print(f"gripper-sensor-failure: no seed finished: {finished.error_line()}", file=sys.stderr)
        return 1
    seeds = [s for s in seeds if str(s) in finished.results]
    per_seed: dict[int, dict[str, Any]] = {s: finished.results[str(s)] for s in seeds}
    first = per_seed[seeds[0]]
    traces = first.get("traces")
    summary = {
        "experiment": "gripper-sensor-failure",
        "seeds": seeds,
        "tests": args.tests,
        "interactions": args.interactions,
        "interaction_s": args.interaction_s,
        "failure": {"offset_mN": FAILURE_OFFSET_MN, "from_s_of_first_interaction": FAILURE_AT_S},
        "offsets": offsets,
        "teacher": args.teacher,
        "teacher_trials": args.teacher_trials,
        "max_epochs": args.max_epochs,
        "per_seed": {str(s): {k: v for k, v in per_seed[s].items() if k != "traces"} for s in seeds},
        "median": medians(per_seed),
    }
    if finished.errors:
        summary["errors"] = finished.errors
    write_json_atomic(args.summary, summary)
    if args.plots is not None and traces is not None:
        from hil.experiments.gripper_plots import plot_all

        args.plots.mkdir(parents=True, exist_ok=True)
        plot_all(args.plots, traces, first, tests=args.tests)
    med = summary["median"]
    say(
        f"gripper-sensor-failure: seeds {seeds[0]}..{seeds[-1]}: median total drops {med['total_drops']}, "
        f"tests adapted within 6 (median) {med['adapted_within_6']}, supervised dropped with the failure on "
        f"{len(med['seeds_supervised_drops_with_failure'])} of {len(seeds)} seeds"
        + (f", sweep (offset mN: median drops) {med['offset_sweep_supervised_drops']}" if offsets else "")
        + f"; summary {args.summary}"
    )
    return finished.exit_code("gripper-sensor-failure")
