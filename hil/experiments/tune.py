"""``hil tune CONFIG --param KEY=DIST ...``: hyper-parameter search on the simulated rig, with Ray Tune.

A trial is one sampled config (the config file with the ``--param`` keys set, built and validated
by the config loader) run in lockstep from scratch on each tuning seed (``--seeds``, in order):
learn until the ball stays up for ``--stop-when-balanced`` ticks or ``--max-failures`` failures.
Its metric, ``failures_to_balance``, is the median over the seeds of the failures before
balancing, a seed that did not balance counting as ``max_failures + 1`` (finite, so the median,
the scheduler and the JSON report all see one consistent number; more than half the seeds
unbalanced gives ``max_failures + 1``).

Tune hears from a trial after each seed: the median over the seeds run so far. So an intermediate
result, and with it each rung of the asynchronous successive-halving scheduler (ASHA,
``training_iteration`` = seeds run), compares trials on the same first k seeds: a trial is
stopped at rung k only for being worse than the others on exactly those seeds. Reports per chunk
of ticks inside a seed would let ASHA stop sooner, but the partial failure count of a seed says
little about when it will balance (a learner fails most often just before it learns, Fig. 12),
and the rung would compare learning curves whose end is unknown; one seed costs at most
``--max-failures`` failures (about 30 s of one CPU at 3,000), which bounds what a bad trial wastes.

Reproducible: the search's random sampling is seeded (``--search-seed``) and a trial's result is a
pure function of its config and seeds (lockstep, virtual time). Which trials ASHA stops depends on
the order their results arrive, which with more than one trial at a time depends on timing; with
``--concurrency 1`` it is deterministic too.

The held-out rule: the tuning seeds choose, the held-out seeds (``--held-out``, disjoint from
``--seeds``) only report. The best trial (the best metric of those that ran every tuning seed,
ties to the earlier trial) and the untuned config are run on the held-out seeds, and the untuned
config also on the tuning seeds, side by side.

Outputs: a table on stdout, ``--report`` (JSON: every trial, the best, the held-out comparison),
``--plot`` (PNG), ``--out`` (the best config as TOML for ``hil run``: the input with the tuned keys
and the rig id ``<id>-tuned``). Tune's own files go under ``--storage`` (``var/tune``), its output
and Ray's driver log into ``<storage>/<name>/ray-driver.log``.

Ray (the ``cluster`` extra) is imported here only; without it the command says so in one line,
exit 2. ``--executor ray`` starts a local instance with ``--cpus`` CPUs; ``ray:ADDRESS`` connects to
a running cluster, to which this checkout's packages are shipped (Ray's ``py_modules``). Called
in a process where Ray is already initialised (a notebook's, the tests'), it uses that Ray as it
is and leaves it running. Trials reuse their actors: a process per CPU, not per trial.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from hil.experiments.tune_output import best_toml, plot_tune, trial_table
from hil.experiments.tune_space import ParamSpec, Scalar, build_config, check_specs, parse_params

if TYPE_CHECKING:
    from ray.tune import ResultGrid

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
METRICS = ("failures_to_balance",)
"""What a trial can be scored on (each seed's failures before balancing, median over seeds)."""
SCHEDULER_METRIC = "scheduler_score"
"""What ASHA ranks on: the metric with ties among unbalanced seeds broken (:func:`run_seed`)."""


# --------------------------------------------------------------------------------------------------
# One seed, one trial: pure functions of the config and the seeds
# --------------------------------------------------------------------------------------------------


def run_seed(
    table: dict[str, Any],
    source: str,
    values: dict[str, Scalar],
    seed: int,
    stop_when_balanced: int,
    max_failures: int,
) -> dict[str, Any]:
    """One seed of one config: learn in lockstep from scratch until balanced or ``max_failures``.

    Args:
        table: the config file as parsed TOML; ``values`` set dotted keys in it (none: as it is).
        source: the config file's path (its name in errors, its folder for relative paths).

    Returns:
        ``seed``, ``failures``, ``balanced``, ``ticks``, ``score`` (failures, or ``max_failures +
        1`` if it did not balance) and ``wall_s``.

    Raises:
        ConfigError: if the config refuses ``values``.
    """
    from hil.experiments.lockstep import run_lockstep

    config = build_config(table, values, Path(source))
    _, summary = run_lockstep(
        config, seed=seed, stop_when_balanced=stop_when_balanced, max_failures=max_failures
    )
    balanced = bool(summary["balanced"])
    return {
        "seed": seed,
        "failures": int(summary["failures"]),
        "balanced": balanced,
        "ticks": int(summary["ticks"]),
        "score": int(summary["failures"]) if balanced else max_failures + 1,
        "longest_run_ticks": int(summary["longest_run_ticks"]),
        # The scheduler's score: the same, with unbalanced seeds ranked by how near they came (a
        # longer longest run ranks better, within (max_failures + 1, max_failures + 2)).
        "scheduler_score": int(summary["failures"])
        if balanced
        else max_failures
        + 2
        - min(int(summary["longest_run_ticks"]), stop_when_balanced) / stop_when_balanced,
        "wall_s": round(float(summary["wall_s"]), 3),
    }


def median_score(runs: Sequence[dict[str, Any]], key: str = "score") -> float:
    """The median of the runs' scores (a seed that did not balance: ``max_failures + 1``), or of
    their ``scheduler_score``."""
    return float(statistics.median(r[key] for r in runs))


def trainable(
    params: dict[str, Any],
    *,
    table: dict[str, Any],
    source: str,
    seeds: Sequence[int],
    stop_when_balanced: int,
    max_failures: int,
) -> None:
    """Tune's function trainable: the trial's seeds in order, one report after each.

    Each report holds the running median (``failures_to_balance``), ``seeds_done`` and the seed's
    own ``seed``, ``seed_failures``, ``seed_balanced`` and ``seed_ticks``.
    """
    from ray import tune

    runs: list[dict[str, Any]] = []
    for seed in seeds:
        run = run_seed(table, source, dict(params), seed, stop_when_balanced, max_failures)
        runs.append(run)
        tune.report(
            {
                "failures_to_balance": median_score(runs),
                SCHEDULER_METRIC: median_score(runs, "scheduler_score"),
                "seeds_done": len(runs),
                "balanced_seeds": sum(r["balanced"] for r in runs),
                "seed": seed,
                "seed_failures": run["failures"],
                "seed_balanced": run["balanced"],
                "seed_ticks": run["ticks"],
                "seed_longest_run_ticks": run["longest_run_ticks"],
            }
        )


# --------------------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------------------


def _seeds(text: str) -> list[int]:
    from hil.experiments.gripper_sensor_failure import parse_seeds

    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def positive_int(text: str) -> int:
    """An integer >= 1, for argparse."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _executor(text: str) -> str | None:
    """``ray`` / ``ray:`` -> None (a local instance), ``ray:ADDRESS`` -> ADDRESS."""
    kind, _, address = text.partition(":")
    if kind != "ray":
        raise argparse.ArgumentTypeError(f"the executor is ray or ray:ADDRESS, got {text!r}")
    return address.strip() or None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``hil tune``'s options."""
    parser.add_argument("config", type=Path, help="rig config (TOML), e.g. deploy/beam-sim.toml")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=DIST",
        help="a config key and its distribution: uniform:LO:HI, loguniform:LO:HI, int:LO:HI (both "
        "included), choice:A,B,C; e.g. learner.alpha=loguniform:0.1:10 (repeatable)",
    )
    parser.add_argument("--metric", choices=METRICS, default=METRICS[0], help="default failures_to_balance")
    parser.add_argument("--mode", choices=("min", "max"), default="min", help="default min")
    parser.add_argument("--samples", type=positive_int, default=16, help="trials (default 16)")
    parser.add_argument(
        "--seeds", type=_seeds, default="0-4", metavar="A-B", help="tuning seeds (default 0-4; or 1,4,7)"
    )
    parser.add_argument(
        "--held-out",
        type=_seeds,
        metavar="A-B",
        help="seeds the best and the untuned config report on, never tuned on (e.g. 10-19)",
    )
    parser.add_argument("--stop-when-balanced", type=positive_int, default=12000, metavar="N")
    parser.add_argument(
        "--max-failures", type=positive_int, default=3000, metavar="N", help="per seed (default 3000)"
    )
    parser.add_argument("--search-seed", type=int, default=0, help="seeds Tune's sampling (default 0)")
    parser.add_argument(
        "--grace-period", type=positive_int, default=1, metavar="SEEDS", help="ASHA: seeds before a stop"
    )
    parser.add_argument(
        "--reduction-factor", type=float, default=2.0, metavar="ETA", help="ASHA: 1/ETA go on per rung (2)"
    )
    parser.add_argument(
        "--executor",
        type=_executor,
        default="ray",
        metavar="ray[:ADDRESS]",
        help="ray: a local Ray instance (default); ray:ADDRESS: a running cluster (e.g. ray:127.0.0.1:6379)",
    )
    parser.add_argument(
        "--cpus", type=positive_int, default=os.cpu_count() or 1, help="the local instance's CPUs"
    )
    parser.add_argument(
        "--concurrency",
        type=positive_int,
        metavar="N",
        help="trials at a time (default: one per CPU; 1 makes ASHA's stops deterministic too)",
    )
    parser.add_argument("--out", type=Path, metavar="PATH.toml", help="the best config, for hil run")
    parser.add_argument("--report", type=Path, metavar="PATH.json", help="every trial, best, held-out")
    parser.add_argument("--plot", type=Path, metavar="PATH.png", help="the metric against each parameter")
    parser.add_argument(
        "--storage", type=Path, default=Path("var/tune"), metavar="DIR", help="Tune's files (var/tune)"
    )
    parser.add_argument("--name", help="the experiment's folder under --storage (default tune-<time>)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def _import_ray() -> Any:
    """Ray, or None (the caller says which extra brings it)."""
    try:
        import ray
        from ray import tune  # noqa: F401  # Tune is an extra of Ray's own: ray without [tune] lacks it
    except ImportError:
        return None
    return ray


class _Driver:
    """Ray for one ``hil tune``: started or connected, and stopped again if this command started it."""

    def __init__(self, ray: Any, address: str | None, cpus: int, log: Path) -> None:
        self.ray = ray
        self.owned = False
        # Ray's and Tune's driver-side messages go to the log, not the terminal; ours go to stderr.
        logger = logging.getLogger("ray")
        handler = logging.FileHandler(log)
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
        self.handler = handler
        if ray.is_initialized():  # a caller's instance (tests, a notebook): use it, leave it running
            return
        common: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
        if address is None:
            # "local": a new instance even where a `ray start` cluster runs on this machine, which
            # ray.init() without an address would join (and refuse num_cpus for).
            ray.init(
                address="local",
                _node_ip_address="127.0.0.1",
                num_cpus=cpus,
                include_dashboard=False,
                **common,
            )
        else:
            # The cluster runs this checkout's code, whatever its nodes have installed: the four
            # top-level packages, which sit side by side (in a checkout and in site-packages).
            top = Path(__file__).resolve().parents[2]
            modules = [str(top / name) for name in ("hil", "drivers", "learners", "sim_backends")]
            ray.init(address=address, runtime_env={"py_modules": modules}, **common)
        self.owned = True

    def close(self) -> None:
        if self.owned:
            self.ray.shutdown()
        logging.getLogger("ray").removeHandler(self.handler)
        self.handler.close()


def _trial_index(trial_id: str) -> int:
    """Tune's trial ids end in the trial's number in the search's order (``ab12c_00007``)."""
    try:
        return int(trial_id.rsplit("_", 1)[1])
    except (IndexError, ValueError):
        return -1


def _progress_callback(
    ray_tune: Any, total: int, n_seeds: int, mode: str, stream: TextIO | None, keys: Sequence[str]
) -> Any:
    """A Tune callback printing, at each trial's end, the trials done (stopped early, failed), those
    running and the best so far among those that ran every seed."""

    class Progress(ray_tune.Callback):
        def __init__(self) -> None:
            self.last: dict[str, dict[str, Any]] = {}
            self.done = self.stopped = self.errors = 0
            self.best: tuple[float, int, dict[str, Any]] | None = None
            self.started = time.monotonic()

        def on_trial_result(
            self, iteration: int, trials: list[Any], trial: Any, result: dict[str, Any], **info: Any
        ) -> None:
            self.last[trial.trial_id] = result

        def _line(self, trials: list[Any], trial: Any) -> None:
            if stream is None:
                return
            running = sum(1 for t in trials if t.status == "RUNNING" and t is not trial)
            best = "-"
            if self.best is not None:
                value, index, params = self.best
                shown = ", ".join(
                    f"{k.rsplit('.', 1)[-1]}={params[k]:.4g}"
                    if isinstance(params[k], float)
                    else f"{k.rsplit('.', 1)[-1]}={params[k]}"
                    for k in keys
                )
                best = f"{value:g} (trial {index}: {shown})"
            elapsed = time.monotonic() - self.started
            print(
                f"tune: {self.done}/{total} done ({self.stopped} stopped early, {self.errors} failed), "
                f"{running} running, {elapsed:.0f} s; best so far {best}",
                file=stream,
                flush=True,
            )

        def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            self.done += 1
            result = self.last.get(trial.trial_id, {})
            if result.get("seeds_done", 0) < n_seeds:
                self.stopped += 1
            else:
                value = float(result["failures_to_balance"])
                key = value if mode == "min" else -value
                index = _trial_index(trial.trial_id)
                if self.best is None or (key, index) < (
                    (self.best[0] if mode == "min" else -self.best[0]),
                    self.best[1],
                ):
                    self.best = (value, index, dict(trial.config))
            self._line(trials, trial)

        def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            self.done += 1
            self.errors += 1
            self._line(trials, trial)

    return Progress()


def search_space(specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """The specs as Tune's domains (``int``'s HI included: Tune's randint excludes its upper bound)."""
    from ray import tune

    space: dict[str, Any] = {}
    for s in specs:
        if s.dist == "uniform":
            space[s.key] = tune.uniform(s.lo, s.hi)
        elif s.dist == "loguniform":
            space[s.key] = tune.loguniform(s.lo, s.hi)
        elif s.dist == "int":
            space[s.key] = tune.randint(int(s.lo), int(s.hi) + 1)
        else:
            space[s.key] = tune.choice(list(s.values))
    return space


def _records(grid: ResultGrid, specs: Sequence[ParamSpec], n_seeds: int) -> list[dict[str, Any]]:
    """Every trial as a plain record (see :mod:`hil.experiments.tune_output`), in the search's order."""
    records = []
    for i in range(len(grid)):
        result = grid[i]
        frame = result.metrics_dataframe
        rows = [] if frame is None else frame.to_dict("records")
        per_seed = [
            {
                "seed": int(row["seed"]),
                "failures": int(row["seed_failures"]),
                "balanced": bool(row["seed_balanced"]),
                "ticks": int(row["seed_ticks"]),
                "longest_run_ticks": int(row["seed_longest_run_ticks"]),
                "running_metric": float(row["failures_to_balance"]),
                "running_scheduler_score": float(row[SCHEDULER_METRIC]),
            }
            for row in rows
            if "seed" in row and not _missing(row["seed"])
        ]
        trial_id = str((result.metrics or {}).get("trial_id") or Path(result.path).name)
        status = "error" if result.error else ("completed" if len(per_seed) == n_seeds else "stopped")
        records.append(
            {
                "trial": _trial_index(trial_id),
                "trial_id": trial_id,
                "params": {s.key: _plain((result.config or {}).get(s.key)) for s in specs},
                "status": status,
                "seeds_done": len(per_seed),
                "metric": per_seed[-1]["running_metric"] if per_seed else None,
                "scheduler_score": per_seed[-1]["running_scheduler_score"] if per_seed else None,
                "per_seed": per_seed,
                "error": _one_line(result.error) if result.error else None,
            }
        )
    return sorted(records, key=lambda r: r["trial"])


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _plain(value: Any) -> Any:
    """numpy scalars (Tune samples with numpy) as Python's, for TOML and JSON."""
    return value.item() if hasattr(value, "item") else value


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text[:300]


def _best(records: Sequence[dict[str, Any]], mode: str) -> dict[str, Any] | None:
    """The best trial that ran every tuning seed (a stopped trial's metric is on fewer seeds);
    ties go to the better scheduler score (nearer to balancing), then to the earlier trial."""
    done = [r for r in records if r["status"] == "completed"]
    if not done:
        return None
    sign = 1.0 if mode == "min" else -1.0
    return min(done, key=lambda r: (sign * r["metric"], sign * r["scheduler_score"], r["trial"]))


def _seed_text(seeds: Sequence[int]) -> str:
    if list(seeds) == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    return ",".join(str(s) for s in seeds)


def run(args: argparse.Namespace) -> int:
    """``hil tune`` from parsed arguments; returns the exit code.

    Raises:
        ConfigError: for the config file or a ``--param`` it refuses (the CLI prints it, exit 2).
    """
    from hil.common.files import write_json_atomic
    from hil.config import load_config
    from hil.config.tomlconf import load_toml

    def usage(message: str) -> int:
        print(f"hil: tune: {message}", file=sys.stderr)
        return EXIT_USAGE

    try:
        specs = parse_params(args.param)
    except ValueError as exc:
        return usage(str(exc))
    seeds: list[int] = args.seeds
    held_out: list[int] = args.held_out or []
    overlap = sorted(set(seeds) & set(held_out))
    if overlap:
        return usage(f"held-out seeds must not be tuning seeds: {', '.join(map(str, overlap))}")
    if not args.reduction_factor > 1:
        return usage(f"--reduction-factor must be above 1, got {args.reduction_factor:g}")
    if args.grace_period > len(seeds):
        return usage(f"--grace-period {args.grace_period} is more than the {len(seeds)} tuning seeds")
    load_config(args.config)  # the file itself, as hil run would read it (one line, exit 2)
    table = load_toml(args.config)
    source = str(args.config)
    check_specs(table, specs, args.config)  # before Ray starts: an unknown key or refused bound

    ray = _import_ray()
    if ray is None:
        return usage("needs Ray Tune, which comes with the 'cluster' extra: pip install 'hil[cluster]'")

    name = args.name or time.strftime("tune-%Y%m%d-%H%M%S")
    storage = args.storage.resolve()
    (storage / name).mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # the classic reporter, silenced by verbose=0
    # Ctrl-C ends the command (Ray shut down, exit 130) instead of Tune's "interrupted, resume with
    # Tuner.restore" and a comparison run on a partial search.
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    stream = None if args.quiet else sys.stderr
    try:
        driver = _Driver(ray, args.executor, args.cpus, storage / name / "ray-driver.log")
    except (ConnectionError, RuntimeError, ValueError) as exc:
        print(
            f"hil: tune: cannot start or reach Ray ({args.executor or 'local'}): {_one_line(exc)}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    started = time.monotonic()
    try:
        outcome = _search_and_compare(ray, args, specs, table, source, storage / name, stream)
    except KeyboardInterrupt:
        print(f"hil: tune: interrupted; Tune's files are in {storage / name}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        driver.close()
    outcome["wall_s"] = time.monotonic() - started
    report = _report(args, specs, source, outcome, storage / name)
    _print_results(report, specs)
    records, best = report["trials"], report["best"]
    if args.out is not None and best is not None:
        header = [
            f"hil tune {source}: trial {best['trial']} of {args.samples} (search seed {args.search_seed}), "
            f"{args.metric} {best['metric']:g} on seeds {_seed_text(args.seeds)}",
            "tuned: " + ", ".join(f"{k} = {v!r}" for k, v in best["params"].items()),
        ]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(best_toml(table, best["params"], header))
        load_config(args.out)  # what hil run will read: it must load
    if args.report is not None:
        write_json_atomic(args.report, report)
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_tune(
            records,
            specs,
            args.metric,
            len(args.seeds),
            args.plot,
            f"hil tune {source}: {args.samples} trials on seeds {_seed_text(args.seeds)}, "
            f"{report['trials_stopped']} stopped by ASHA",
            cap=args.max_failures + 1,
            best=None if best is None else best["trial"],
        )
    return EXIT_ERROR if best is None else EXIT_OK


def _search_and_compare(
    ray: Any,
    args: argparse.Namespace,
    specs: Sequence[ParamSpec],
    table: dict[str, Any],
    source: str,
    folder: Path,
    stream: TextIO | None,
) -> dict[str, Any]:
    """The search on Ray, then the untuned config on the tuning seeds and it and the best on the
    held-out seeds (as Ray tasks). Returns ``records``, ``best``, ``comparison`` (runs by label),
    ``tune_wall_s``, ``cpus`` and ``concurrency``."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator

    seeds: list[int] = args.seeds
    held_out: list[int] = args.held_out or []
    started = time.monotonic()
    cpus = int(ray.cluster_resources().get("CPU", 1))
    concurrency = args.concurrency or cpus
    if stream is not None:
        print(
            f"tune: {args.samples} trials of {', '.join(s.describe() for s in specs)} on seeds "
            f"{_seed_text(seeds)}, {concurrency} at a time on {cpus} CPUs; ASHA after each seed "
            f"(grace {args.grace_period}, eta {args.reduction_factor:g}); Tune's files in {folder}",
            file=stream,
            flush=True,
        )
    limits = {"stop_when_balanced": args.stop_when_balanced, "max_failures": args.max_failures}
    fn: Callable[..., None] = tune.with_parameters(
        trainable, table=table, source=source, seeds=list(seeds), **limits
    )
    tuner = tune.Tuner(
        tune.with_resources(fn, {"cpu": 1}),
        param_space=search_space(specs),
        tune_config=tune.TuneConfig(
            # No metric here: the scheduler has its own (Tune refuses one in both places), and
            # the best trial is chosen below, on the metric, among those that ran every seed.
            num_samples=args.samples,
            # The next trial runs in the actor the last one finished in (same resources): a trial
            # is a pure function of its config and seeds, so only the ~2 s of starting a worker
            # and importing the rig (loading the fast core's kernels) per trial is saved.
            reuse_actors=True,
            search_alg=BasicVariantGenerator(max_concurrent=concurrency, random_state=args.search_seed),
            scheduler=ASHAScheduler(
                metric=SCHEDULER_METRIC,
                mode=args.mode,
                time_attr="training_iteration",
                max_t=len(seeds),
                grace_period=args.grace_period,
                reduction_factor=args.reduction_factor,
            ),
        ),
        run_config=tune.RunConfig(
            name=folder.name,
            storage_path=str(folder.parent),
            verbose=0,
            callbacks=[
                _progress_callback(tune, args.samples, len(seeds), args.mode, stream, [s.key for s in specs])
            ],
        ),
    )
    grid = tuner.fit()
    tune_wall = time.monotonic() - started
    records = _records(grid, specs, len(seeds))
    best = _best(records, args.mode)

    remote = ray.remote(num_cpus=1)(run_seed)
    jobs: list[tuple[str, list[int], dict[str, Scalar]]] = [("default_tuned_seeds", seeds, {})]
    if held_out:
        if best is not None:
            jobs.append(("best_held_out", held_out, best["params"]))
        jobs.append(("default_held_out", held_out, {}))
    if stream is not None:
        what = "the untuned config on the tuning seeds" + (
            f", the best and the untuned on held-out seeds {_seed_text(held_out)}" if held_out else ""
        )
        print(f"tune: search done in {tune_wall:.0f} s; running {what}", file=stream, flush=True)
    refs = {
        label: [
            remote.remote(table, source, values, s, args.stop_when_balanced, args.max_failures) for s in ss
        ]
        for label, ss, values in jobs
    }
    return {
        "records": records,
        "best": best,
        "comparison": {label: ray.get(r) for label, r in refs.items()},
        "tune_wall_s": tune_wall,
        "cpus": cpus,
        "concurrency": concurrency,
    }


def _report(
    args: argparse.Namespace, specs: Sequence[ParamSpec], source: str, outcome: dict[str, Any], folder: Path
) -> dict[str, Any]:
    """The ``--report`` document (also what the summary lines are printed from)."""
    seeds: list[int] = args.seeds
    held_out: list[int] = args.held_out or []
    records = outcome["records"]
    comparison = outcome["comparison"]

    def summary(runs: list[dict[str, Any]] | None) -> dict[str, Any] | None:
        if runs is None:
            return None
        return {
            "seeds": [r["seed"] for r in runs],
            "metric": median_score(runs),
            "balanced_seeds": sum(r["balanced"] for r in runs),
            "per_seed": runs,
        }

    return {
        "command": "tune",
        "config": source,
        "params": [s.describe() for s in specs],
        "metric": args.metric,
        "metric_note": f"median over seeds of failures before balancing; a seed that did not balance "
        f"counts as max_failures + 1 = {args.max_failures + 1}",
        "mode": args.mode,
        "samples": args.samples,
        "search_seed": args.search_seed,
        "seeds": seeds,
        "held_out_seeds": held_out,
        "stop_when_balanced": args.stop_when_balanced,
        "max_failures": args.max_failures,
        "scheduler": {
            "kind": "asha",
            "time_attr": "training_iteration (seeds run)",
            "max_t": len(seeds),
            "grace_period": args.grace_period,
            "reduction_factor": args.reduction_factor,
        },
        "executor": f"ray:{args.executor}" if args.executor else "ray (local)",
        "cpus": outcome["cpus"],
        "concurrency": outcome["concurrency"],
        "tune_wall_s": round(outcome["tune_wall_s"], 1),
        "wall_s": round(outcome["wall_s"], 1),
        "trials_completed": sum(r["status"] == "completed" for r in records),
        "trials_stopped": sum(r["status"] == "stopped" for r in records),
        "trials_failed": sum(r["status"] == "error" for r in records),
        "trials": records,
        "best": outcome["best"],
        "default": {"tuned_seeds": summary(comparison.get("default_tuned_seeds"))},
        "held_out": {
            "seeds": held_out,
            "best": summary(comparison.get("best_held_out")),
            "default": summary(comparison.get("default_held_out")),
        }
        if held_out
        else None,
        "out": str(args.out) if args.out else None,
        "storage": str(folder),
    }


def _print_results(report: dict[str, Any], specs: Sequence[ParamSpec]) -> None:
    """The trial table and the summary lines, on stdout."""
    records, best, metric = report["trials"], report["best"], report["metric"]
    seeds, held_out = report["seeds"], report["held_out_seeds"]
    n_stopped = report["trials_stopped"]

    print(trial_table(records, specs, metric, len(seeds)))
    default_tuned = report["default"]["tuned_seeds"]
    if best is None:
        print(f"no trial ran every tuning seed ({n_stopped} stopped, {report['trials_failed']} failed)")
    else:
        shown = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in best["params"].items()
        )
        print(
            f"best: trial {best['trial']} ({shown}): {metric} {best['metric']:g} on tuning seeds "
            f"{_seed_text(seeds)} (untuned config {default_tuned['metric']:g})"
        )
    if report["held_out"] is not None:
        hb, hd = report["held_out"]["best"], report["held_out"]["default"]
        best_text = (
            "-" if hb is None else f"{hb['metric']:g} ({hb['balanced_seeds']}/{len(held_out)} balanced)"
        )
        print(
            f"held-out seeds {_seed_text(held_out)}: best {best_text}, untuned config "
            f"{hd['metric']:g} ({hd['balanced_seeds']}/{len(held_out)} balanced)"
        )
    print(
        f"{len(records)} trials, {n_stopped} stopped early by ASHA; search {report['tune_wall_s']:.0f} s, "
        f"all {report['wall_s']:.0f} s"
    )
