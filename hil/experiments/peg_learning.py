"""``hil experiment peg-learning``: seed 000's peg-in-hole learning curve (Fig. 7) beside baselines.

For each seed, every selected controller (:mod:`hil.experiments.peg_controllers`: the learner, the
open-loop push, the PD servo to the nominal hole, the untrained network) runs ``--trials`` trials
of at most 100 steps in :class:`~sim_backends.bullet.peg.PegWorld`. The world of a seed draws the
same trials (start pose, backlash offset) for every controller, so their numbers compare trial for
trial. The reinforcement is the paper's evaluation (:func:`sim_backends.tasks.peg.evaluation`) after every
step; success is the true tip 25 mm deep inside the bore.

Per trial: final evaluation, success, insertion time (steps, 100 for a failed trial), the largest
sensed force component and the deepest peg-hole interpenetration. Per controller and seed, over
trials 400-800 (the paper's plateau; the last half for shorter runs): mean final evaluation and
success rate; insertion time of the first 100 successful trials and of the last 100 trials.

Seeds: ``--seeds 10-19``, ``--seeds 1,4,7``, or a count N: seeds S .. S+N-1 from ``--first-seed S``.
Seeds 0-9 are the tuning seeds (every
hyper-parameter and interface choice was made on them), 10-19 the held-out ones that report.
Progress goes to stderr: a line redrawn in place on a terminal (plain lines every few seconds
elsewhere), a line of its own every ``PROGRESS_EVERY`` trials and one per finished run.
``--summary`` writes everything as JSON; ``--plots`` draws Fig. 7 (final evaluation, success rate
and insertion time, moving means over 25 trials, or all of a shorter run) per seed and averaged
over the seeds, with the baselines drawn in and the reported window shaded; ``--replot`` redraws
the averaged figure from summaries.

A long run loses nothing when it is killed: the (seed, controller) runs go through the executor
seam (:mod:`hil.experiments.executor`, ``--executor local[:JOBS]`` or ``ray[:ADDRESS]``), each
finished one appended at once to ``--results`` (default: the summary's name with ``.jsonl``), and
``--resume`` runs only those not there (same trials, variant, window, world and code).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.progress import ProgressLine
from hil.experiments.peg_controllers import CONTROLLERS, DEFAULT_VARIANT, VARIANTS, Variant, make_controller

SMOOTH = 25  # Fig. 7: "a moving-average window of 25 consecutive values"
WINDOW_START = 400  # Fig. 7: "levels off close to 1 after about 400 trials"
TARGET_EVALUATION = 0.95
TARGET_SUCCESS = 0.95
BASELINE_SUCCESS_MAX = 0.2  # a baseline that succeeds more often means the world is too easy
PROGRESS_EVERY = 100  # trials between the progress lines that stay (between them: a redrawn line)


def run_trials(
    seed: int,
    trials: int,
    controller: str = "learner",
    *,
    variant: Variant | str = DEFAULT_VARIANT,
    progress: bool = True,
    first_trial: int = 0,
) -> dict[str, list[float]]:
    """Run trials ``first_trial`` .. ``trials - 1`` of one controller on seed ``seed``'s trials.

    ``first_trial`` > 0 draws the earlier trials from the seed's trial stream without running
    them (for controllers that do not learn, whose earlier trials change nothing). With
    ``progress``, stderr shows the trial, the success rate so far and the time left: redrawn in
    place on a terminal in the main process, plain lines every few seconds elsewhere (a log, or a
    worker process of ``--jobs``, whose lines would otherwise overwrite each other's).

    Returns:
        per-trial lists: ``final_evaluation``, ``success`` (0/1), ``steps``, ``peak_force_n`` (largest
        sensed |Fx|, |Fy| or |Fz|), ``max_penetration_mm`` (paper mm), ``max_position_uncertainty_mm``
        (largest lateral distance between the sensed and the true tip), ``lateral_offset_mm`` and
        ``depth_mm`` of the true tip at the end.

    Raises:
        KeyError: for an unknown controller or variant name.
    """
    from sim_backends.bullet.peg import PegWorld
    from sim_backends.tasks.peg import PegTask

    v = VARIANTS[variant] if isinstance(variant, str) else variant
    ctl = make_controller(controller, v, seed)
    task = PegTask()
    keys = ("final_evaluation", "success", "steps", "peak_force_n", "max_penetration_mm")
    extra = ("max_position_uncertainty_mm", "lateral_offset_mm", "depth_mm")
    out: dict[str, list[float]] = {k: [] for k in (*keys, *extra)}
    t0 = time.monotonic()
    line = None
    if progress:
        line = ProgressLine(sys.stderr, tty=None if multiprocessing.parent_process() is None else False)
    with PegWorld(seed=seed) as world:
        for _ in range(first_trial):
            world.draw_trial()
        for trial in range(first_trial, trials):
            sensed = world.reset()
            task.reset()
            ctl.start(sensed)
            peak = uncertainty = 0.0
            while True:
                sensed = world.step(ctl.act(sensed))
                ev = task.evaluate(sensed, world.inserted())
                ctl.learn(ev.reinforcement, sensed, ev.done)
                peak = max(peak, float(np.max(np.abs(sensed[5:8]))))
                uncertainty = max(uncertainty, world.position_uncertainty_mm())
                if ev.done:
                    break
            for key, value in zip(
                keys,
                (ev.reinforcement, float(ev.success), float(ev.steps), peak, world.max_penetration_mm),
                strict=True,
            ):
                out[key].append(value)
            out["max_position_uncertainty_mm"].append(uncertainty)
            out["lateral_offset_mm"].append(world.lateral_offset_mm())
            out["depth_mm"].append(world.depth_mm())
            if line is None:
                continue
            elapsed = time.monotonic() - t0
            if (trial + 1) % PROGRESS_EVERY == 0:
                recent = slice(-PROGRESS_EVERY, None)
                stats = ", ".join(f"{k} {val:.2f}" for k, val in ctl.stats().items() if k != "updates")
                line.note(
                    f"peg-learning: seed {seed} {ctl.name}: trial {trial + 1}/{trials}, last "
                    f"{PROGRESS_EVERY}: evaluation {np.mean(out['final_evaluation'][recent]):.3f}, "
                    f"success {np.mean(out['success'][recent]):.2f}, steps "
                    f"{np.mean(out['steps'][recent]):.1f}{', ' + stats if stats else ''} ({elapsed:.0f} s)"
                )
            elif trial + 1 < trials and line.due():
                done = trial + 1 - first_trial
                left = elapsed / done * (trials - trial - 1)
                line.show(
                    f"peg-learning: seed {seed} {ctl.name}: trial {trial + 1}/{trials}, success "
                    f"{np.mean(out['success']):.2f} so far, {elapsed:.0f} s, about {left:.0f} s left"
                )
    if line is not None:
        line.close()
    return out


def window_start(trials: int) -> int:
    """First trial (0-based) of the reported window: 400, or half of a shorter run."""
    return WINDOW_START if trials > WINDOW_START else trials // 2


def summarize(results: dict[str, list[float]], learns: bool, first_trial: int = 0) -> dict[str, Any]:
    """One controller's numbers on one seed: window means, insertion times, forces, penetration.

    ``results`` holds trials ``first_trial`` onwards. ``met`` (learners only): mean final
    evaluation >= 0.95 and success >= 95 % over the window, and insertion faster at the end than at
    the start: the mean insertion time (steps, 100 for a failed trial) of the last 100 trials below
    that of the first 100 successful ones (Fig. 7b).
    """
    ev = np.asarray(results["final_evaluation"])
    ok = np.asarray(results["success"]) > 0.5
    steps = np.asarray(results["steps"])
    total = first_trial + ev.size
    lo_trial = window_start(total)
    lo = max(0, lo_trial - first_trial)
    n = ev.size
    successful = steps[ok]
    first = float(np.mean(successful[:100])) if successful.size else None
    last = float(np.mean(steps[-100:])) if n else None
    faster = bool(first is not None and last is not None and last < first)
    window_ev = float(np.mean(ev[lo:])) if n > lo else float("nan")
    window_ok = float(np.mean(ok[lo:])) if n > lo else float("nan")
    out: dict[str, Any] = {
        "trials": total,
        "first_trial": first_trial,
        "window": [lo_trial, total],
        "mean_final_evaluation_window": window_ev,
        "success_rate_window": window_ok,
        "success_rate_all": float(np.mean(ok)) if n else float("nan"),
        "mean_insertion_steps_first_100_successful": first,
        "mean_insertion_steps_last_100_trials": last,
        "insertion_time_improved": faster,
        "median_peak_force_n_window": float(np.median(results["peak_force_n"][lo:])) if n > lo else None,
        "max_penetration_mm": float(np.max(results["max_penetration_mm"])) if n else None,
        "median_max_position_uncertainty_mm": float(np.median(results["max_position_uncertainty_mm"]))
        if n
        else None,
    }
    if learns:
        out["met"] = bool(window_ev >= TARGET_EVALUATION and window_ok >= TARGET_SUCCESS and faster)
    return out


def _job(
    seed: int, trials: int, controller: str, variant: Variant, progress: bool, window_only: bool
) -> dict[str, Any]:
    t0 = time.monotonic()
    learns = controller == "learner"
    first = window_start(trials) if window_only and not learns else 0
    results = run_trials(seed, trials, controller, variant=variant, progress=progress, first_trial=first)
    summary = summarize(results, learns=learns, first_trial=first)
    summary["wall_time_s"] = time.monotonic() - t0
    summary["per_trial"] = results
    return summary


# The modules whose code makes a run's numbers: results made by other code are not resumed.
_RESULT_MODULES = (
    "sim_backends.bullet.peg",
    "sim_backends.tasks.peg",
    "hil.experiments.peg_controllers",
    "learners.srv_backprop",
    "hil.experiments.peg_learning",
)


def _options(trials: int, variant: Variant, window_only: bool) -> dict[str, Any]:
    """What a finished run's numbers depend on besides seed and controller (checked on --resume)."""
    from hil.experiments.parts import source_digest
    from sim_backends.bullet.peg import PegWorldConfig

    return {
        "code": source_digest(*_RESULT_MODULES),
        "trials": trials,
        "variant": dataclasses.asdict(variant),
        "baselines_window_only": bool(window_only),
        "world": dataclasses.asdict(PegWorldConfig()),
    }


def run_experiment(
    seeds: list[int],
    trials: int,
    controllers: list[str],
    variant: Variant,
    jobs: int = 2,
    progress: bool = True,
    baselines_window_only: bool = False,
    results: Path | None = None,
    resume: bool = False,
    executor: str | None = None,
) -> dict[str, Any]:
    """Every (seed, controller) pair on the executor seam; returns the summary dict.

    ``baselines_window_only``: controllers that do not learn run only the window's trials (the
    same trials as the learner's window; the earlier ones are drawn, not run).
    ``results``: each finished pair is appended there (unit ``"<seed>/<controller>"``) at once; with
    ``resume`` the pairs already there are read instead of run (None: a temporary file).
    ``executor``: ``--executor``'s spec (None: ``jobs`` local processes).

    Raises:
        KeyError: for an unknown controller name (before anything runs).
        SeamError: for a bad executor, or ``resume`` on the results of other options.
        OSError: when the results cannot be written.
    """
    from hil.experiments.executor import Unit, parse_executor, run_units

    for name in controllers:
        if name not in CONTROLLERS:
            raise KeyError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
    spec = parse_executor(executor, jobs)
    # A worker's own progress lines only where they reach stderr (not from a Ray worker).
    worker_progress = progress and spec.kind == "local"
    units = [
        Unit(
            f"{s}/{c}",
            s,
            functools.partial(_job, s, trials, c, variant, worker_progress, baselines_window_only),
        )
        for s in seeds
        for c in controllers
    ]

    def line(_key: str, r: dict[str, Any]) -> str:
        return f"done in {r['wall_time_s']:.0f} s, success {r['success_rate_all']:.2f} over its trials"

    with tempfile.TemporaryDirectory(prefix="peg-learning-") as tmp:
        finished = run_units(
            "peg-learning",
            units,
            _options(trials, variant, baselines_window_only),
            executor=spec,
            results=results if results is not None else Path(tmp) / "results.jsonl",
            resume=resume,
            quiet=not progress,
            metric=lambda r: r["success_rate_window"],
            metric_name="window success",
            describe=line,
        )
    if finished.errors:  # aggregate needs every pair: name the first that raised
        raise RuntimeError(f"peg-learning: {finished.error_line()}")
    per_seed: dict[int, dict[str, Any]] = {
        s: {c: finished.results[f"{s}/{c}"] for c in controllers} for s in seeds
    }
    return {
        "seeds": seeds,
        "trials": trials,
        "controllers": controllers,
        "per_seed": {str(s): {c: per_seed[s][c] for c in controllers} for s in seeds},
        "aggregate": aggregate(per_seed, controllers),
    }


def aggregate(per_seed: dict[int, dict[str, Any]], controllers: list[str]) -> dict[str, Any]:
    """Across seeds, per controller: window means per seed, their medians, seeds met, baseline check."""
    out: dict[str, Any] = {}
    for c in controllers:
        rows = [per_seed[s][c] for s in sorted(per_seed)]
        ev = [r["mean_final_evaluation_window"] for r in rows]
        ok = [r["success_rate_window"] for r in rows]
        entry: dict[str, Any] = {
            "evaluation_window": ev,
            "success_window": ok,
            "median_evaluation_window": statistics.median(ev),
            "median_success_window": statistics.median(ok),
            "max_penetration_mm": max(r["max_penetration_mm"] for r in rows),
        }
        if c == "learner":
            entry["seeds_met"] = [s for s in sorted(per_seed) if per_seed[s][c]["met"]]
        else:
            entry["success_all_trials"] = float(np.mean([r["success_rate_all"] for r in rows]))
            entry["first_trial"] = rows[0]["first_trial"]
            entry["too_easy"] = entry["success_all_trials"] > BASELINE_SUCCESS_MAX
        out[c] = entry
    return out


def _smooth(values: np.ndarray) -> np.ndarray:
    """Trailing moving average over up to SMOOTH values."""
    c = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, values.size + 1)
    lo = np.maximum(0, idx - SMOOTH)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_seeds(summaries: list[dict[str, Any]], path: Path, title: str | None = None) -> None:
    """Draw :func:`seeds_figure` into the PNG ``path``."""
    from hil.experiments.plots import _pyplot

    fig = seeds_figure(summaries, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    _pyplot().close(fig)


def seeds_figure(summaries: list[dict[str, Any]], title: str | None = None) -> Any:
    """Fig. 7 over seeds (a matplotlib Figure): per run and controller, the mean across its seeds of
    the moving averages (over 25 trials, or all of a shorter run) of the final evaluation, the
    success rate and the insertion time.

    A learner is labelled with its variant; baselines that every run shares (same seeds, same
    trials) are drawn once. Baselines run only over the window start there. The reported window
    (trials 400-800, or the last half of a shorter run) is shaded; the title, the window's label and
    the axes follow the number of trials, so that a short run (``--trials 30``) is labelled for what
    it is.
    """
    from hil.experiments.plots import _pyplot

    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, (a, m, b) = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    drawn: set[tuple[str, tuple[int, ...]]] = set()
    trials = max(int(summary["trials"]) for summary in summaries)
    lowest = 0.5
    for summary in summaries:
        seeds = tuple(summary["seeds"])
        variant = summary.get("variant", {}).get("name", "?")
        for c in summary["controllers"]:
            label = f"{c} ({variant})" if c in ("learner", "untrained") else c
            if (label, seeds) in drawn:
                continue
            drawn.add((label, seeds))
            rows = [summary["per_seed"][str(s)][c] for s in seeds]
            ev = np.mean([_smooth(np.asarray(r["per_trial"]["final_evaluation"])) for r in rows], axis=0)
            steps = np.mean([_smooth(np.asarray(r["per_trial"]["steps"])) for r in rows], axis=0)
            ok = np.mean([_smooth(np.asarray(r["per_trial"]["success"])) for r in rows], axis=0)
            trial = rows[0]["first_trial"] + np.arange(1, ev.size + 1)
            style = "-" if c == "learner" else "--"
            lowest = min(lowest, float(np.min(ev)))
            a.plot(trial, ev, style, label=label)
            m.plot(trial, ok, style, label=label)
            b.plot(trial, steps, style, label=label)
    lo = window_start(trials)
    window = f"window: trials {lo}-{trials}"  # as the summary line says (0-based lo: trial lo + 1 first)
    for axes in (a, m, b):
        axes.axvspan(lo + 0.5, trials + 0.5, color="0.92", zorder=0, label=window if axes is m else None)
    a.set_xlim(0.5, trials + 0.5)
    a.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))  # whole trials, also a few
    a.set_ylabel("final evaluation")
    a.set_ylim(min(0.5, np.floor(lowest * 10) / 10), 1.02)
    m.legend(loc="upper left", fontsize="small", ncol=2)  # the success panel has room above its curves
    m.set_ylabel("success rate")
    m.set_ylim(0, 1.02)
    b.set_ylabel("insertion time, steps")
    b.set_ylim(0, 105)
    b.set_xlabel("trial")
    seeds = summaries[0]["seeds"]
    span = f"seed {seeds[0]}" if len(seeds) == 1 else f"averaged over seeds {seeds[0]}-{seeds[-1]}"
    means = f"{min(SMOOTH, trials)}-trial means" if trials > 1 else "one trial"
    fig.suptitle(title or f"peg-in-hole, seed 000 Fig. 7: {means}, {span}")
    return fig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment peg-learning`` sub-parser."""
    parser.add_argument(
        "--seeds", default="1", help="10-19, 1,4,7, or a count N from --first-seed (default 1)"
    )
    parser.add_argument(
        "--first-seed", "--seed", dest="first_seed", type=int, default=0, help="first seed (default 0)"
    )
    parser.add_argument("--trials", type=int, default=800, help="trials per seed and controller (paper: 800)")
    parser.add_argument(
        "--controllers",
        default=",".join(CONTROLLERS),
        help=f"comma-separated, from {', '.join(CONTROLLERS)} (default all)",
    )
    parser.add_argument(
        "--variant",
        choices=sorted(VARIANTS),
        default=DEFAULT_VARIANT,
        help=f"the learner's interface (default {DEFAULT_VARIANT}: the paper's network and outputs)",
    )
    parser.add_argument(
        "--learning-rate", type=float, default=None, help="all three rates (default: the variant's)"
    )
    parser.add_argument(
        "--sigma-scale",
        type=float,
        default=None,
        help="search width scale (default: the variant's; 1 = paper)",
    )
    parser.add_argument(
        "--baselines-window-only",
        action="store_true",
        help="controllers that do not learn run only the window's trials (400-800, or the last half of a "
        "shorter run), the same trials",
    )
    parser.add_argument("--jobs", type=int, default=2, help="processes of the default executor (default 2)")
    from hil.experiments.executor import add_arguments as add_executor_arguments

    add_executor_arguments(parser)
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write peg_learning_seed<N>.png and peg_learning_seeds.png here",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument(
        "--replot",
        type=Path,
        nargs="+",
        metavar="SUMMARY",
        help="run nothing: draw peg_learning_seeds.png into --plots from these summaries' per-trial data",
    )


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0, or 2 for bad options)."""
    from hil.common.files import write_json_atomic

    if args.replot:
        if args.plots is None:
            print("peg-learning: --replot needs --plots DIR", file=sys.stderr)
            return 2
        try:
            summaries = [json.loads(p.read_text()) for p in args.replot]
            plot_seeds(summaries, args.plots / "peg_learning_seeds.png")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"peg-learning: --replot: {exc}", file=sys.stderr)
            return 2
        return 0
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        print(
            f"peg-learning: --controllers: unknown {bad}; choose from {', '.join(CONTROLLERS)}",
            file=sys.stderr,
        )
        return 2
    if args.trials < 1 or args.jobs < 1:
        print("peg-learning: --trials and --jobs must be >= 1", file=sys.stderr)
        return 2
    from hil.experiments.executor import default_results, parse_seeds

    seeds = parse_seeds(str(args.seeds), args.first_seed)
    variant = VARIANTS[args.variant]
    if args.learning_rate is not None:
        variant = dataclasses.replace(variant, learning_rate=args.learning_rate)
    if args.sigma_scale is not None:
        variant = dataclasses.replace(variant, sigma_scale=args.sigma_scale)
    t0 = time.monotonic()
    summary = run_experiment(
        seeds,
        args.trials,
        controllers,
        variant,
        jobs=args.jobs,
        progress=not args.quiet,
        baselines_window_only=args.baselines_window_only,
        results=args.results or default_results(args.summary, "peg-learning"),
        resume=args.resume,
        executor=args.executor,
    )
    summary["wall_time_s"] = time.monotonic() - t0
    summary["variant"] = {"name": args.variant, **dataclasses.asdict(variant)}
    from sim_backends.bullet.peg import PegWorldConfig

    summary["world"] = dataclasses.asdict(PegWorldConfig())
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    if args.plots is not None:
        for s in seeds:
            one = {**summary, "seeds": [s], "per_seed": {str(s): summary["per_seed"][str(s)]}}
            plot_seeds([one], args.plots / f"peg_learning_seed{s}.png")
        plot_seeds([summary], args.plots / "peg_learning_seeds.png")
    for c in controllers:
        agg = summary["aggregate"][c]
        line = (
            f"peg-learning: {c}: trials {window_start(args.trials)}-{args.trials}, "
            f"median over {len(seeds)} seeds: evaluation {agg['median_evaluation_window']:.3f}, "
            f"success {agg['median_success_window']:.3f}; max penetration {agg['max_penetration_mm']:.4f} mm"
        )
        if c == "learner":
            line += f"; seeds met {agg['seeds_met']}"
        else:
            line += f"; success over all trials {agg['success_all_trials']:.3f}" + (
                " (TOO EASY: > 20 %)" if agg["too_easy"] else ""
            )
        print(line, file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="peg-learning", description=__doc__)
    add_arguments(parser)
    from hil.experiments.executor import one_line_errors

    with one_line_errors("peg-learning"):
        return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
