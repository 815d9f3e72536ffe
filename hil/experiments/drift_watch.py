"""``hil experiment drift-watch``: does the drift watch see a motor change, and nothing else?

For each seed and each command source, in lockstep on a simulated beam (``deploy/beam-sim.toml``):

* a *change* run: the motor's gain is multiplied by ``--gain`` (a ``gain`` fault) from
  ``--change-at`` s on, and the run goes on for ``--after`` s; the result is the latency from the
  change to the first ``model_drift`` event (None: none within ``--after``), and any
  ``model_drift`` before the change counts as a false alarm;
* a *silent* run: ``--silent`` s of rig time without a change; every ``model_drift`` is a false
  alarm. Its peak ratio of each channel's window NIS mean to its bound says how close it came.

The command sources (``--commands``):

* ``learner``: the config's learner, learning from scratch (failures, recoveries and all);
* ``balanced``: the same learner once it has kept the ball up for ``--balanced-ticks`` (learnt on
  the seed, then carried over, still learning, into the runs on a fresh rig);
* ``lqr``: the LQR baseline of :mod:`hil.experiments.beam_learning` (the filter's model, fixed);
* ``square``: an open-loop square wave of +-``--amplitude`` V (10) and ``--square-period`` s (0.6)
  on the learner's ticks (the task's recovery takes over after each failure, about 40 % of the
  time): an excitation at full scale. At 0.6 s the beam swings 8.8 deg RMS and the ball's
  linearised model still fits; at a 1 s period (11.8 deg RMS, the beam turning at its full 2 rad/s
  for longer) the ball's own channel stops fitting (13 to 22 ``model_drift`` in 10 minutes of
  seeds 0-4 without a change), so the excitation is kept to 0.6 s.

The drift watch only sees what the motor does differently under the command it is given: the
one-step prediction error of a gain change is proportional to the voltage, so a small command (a
balancing learner, the LQR) leaves it close to invisible within the filter's own process noise.
The summary holds the per-seed results and, per command, the median latency (a seed that did not
fire counts as slower than any that did), the number of seeds that fired and the false alarms.
"""

from __future__ import annotations

import argparse
import functools
import math
import statistics
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import FaultConfig, HilConfig, SimBackendConfig
from learners.base import Learner

COMMANDS = ("learner", "balanced", "lqr", "square")
"""The command sources (see the module docstring)."""


class SquareWave(Learner):
    """An open-loop square wave, +-``amplitude_V`` with period ``period_s``, counted in the learner's
    own ticks (so a recovery pauses it); it learns nothing.

    Args:
        amplitude_V: the command's amplitude, V.
        period_s: the wave's period, s.
        tick_s: the loop period, s.
        action_gain_V: the task's action gain (V per action unit).
    """

    kind = "square-wave"

    def __init__(self, amplitude_V: float, period_s: float, tick_s: float, action_gain_V: float) -> None:
        self.action = amplitude_V / action_gain_V
        self.half_ticks = max(1, round(period_s / tick_s / 2.0))
        self.k = 0

    def act(self, x: np.ndarray) -> np.ndarray:
        self.k += 1
        return np.array([self.action if (self.k // self.half_ticks) % 2 == 0 else -self.action])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        return None

    def end_episode(self) -> None:
        return None

    def parameters(self) -> dict[str, np.ndarray]:
        return {}

    def hyperparameters(self) -> dict[str, Any]:
        return {"action": self.action, "half_ticks": self.half_ticks}


def with_gain_change(config: HilConfig, at_s: float, gain: float) -> HilConfig:
    """``config`` with its simulated motor's gain multiplied by ``gain`` from ``at_s`` s on.

    Raises:
        TypeError: if the backend is not the analytic beam (the one simulator with a gain fault).
    """
    if not isinstance(config.backend, SimBackendConfig):
        raise TypeError(f"a gain change needs the analytic beam, not backend {config.backend.kind!r}")
    fault = FaultConfig(kind="gain", start_s=at_s, magnitude=gain)
    return replace(config, backend=replace(config.backend, faults=(*config.backend.faults, fault)))


def _watch(
    config: HilConfig,
    *,
    seed: int,
    rig_seed: int,
    learner: Learner | None,
    learner_state: dict[str, Any] | None,
    duration_s: float,
    change_at_s: float | None = None,
) -> dict[str, Any]:
    """One lockstep run; its drift events, each channel's peak NIS mean over its bound (from the
    first full window on), and with ``change_at_s`` each channel's window NIS mean just before the
    change and at the end of the run."""
    from hil.core.clock import VirtualClock
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=rig_seed, lockstep=True)
    if learner is not None:
        rig.learner.close()
        rig.learner = learner
    if learner_state is not None:
        rig.learner.load_state_dict(learner_state)
    monitor = rig.drift
    if monitor is None:
        raise ValueError(f"filter {config.filter.kind!r} has no model, so no drift watch")
    peak: dict[str, float] = {}
    update = monitor.update
    ticks = [0]
    before: dict[str, Any] = {}

    def watched(state: Any) -> list[tuple[str, dict[str, Any]]]:
        if change_at_s is not None and not before and state.t >= change_at_s:
            before.update({k: ch["nis_mean"] for k, ch in monitor.stats()["channels"].items()})
        events = update(state)
        ticks[0] += 1
        if ticks[0] >= monitor.window_ticks:  # from the first full window on
            for name, ch in monitor.stats()["channels"].items():
                if ch["nis_bound"] is not None:
                    peak[name] = max(peak.get(name, 0.0), ch["nis_mean"] / ch["nis_bound"])
        return events

    monitor.update = watched  # type: ignore[method-assign]
    held: list[float] = [0.0, 0.0]  # sum of |command| held, ticks
    filter_update = rig.filter.update

    def filtered(reading: Any, command_V: float) -> Any:
        held[0] += abs(command_V)
        held[1] += 1
        return filter_update(reading, command_V)

    rig.filter.update = filtered  # type: ignore[method-assign]
    options = RunOptions(seed=seed, lockstep=True, resume=False, checkpoints=False, duration_s=duration_s)
    session = Session(rig, clock, options)
    summary = session.run()
    events = [
        {"t": round(t, 3), "kind": kind, **detail}
        for t, kind, detail in session.events
        if kind in ("model_drift", "model_fits")
    ]
    end = {k: ch["nis_mean"] for k, ch in monitor.stats()["channels"].items()}
    return {
        "events": events,
        "peak_nis_over_bound": {k: round(v, 3) for k, v in peak.items()},
        "nis_before_change": {k: round(v, 3) for k, v in before.items() if v is not None} or None,
        "nis_at_end": {k: round(v, 3) for k, v in end.items() if v is not None},
        "failures": summary["failures"],
        "ticks": summary["ticks"],
        "mean_abs_command_V": round(held[0] / max(held[1], 1.0), 3),
    }


def run_seed(
    config: HilConfig,
    seed: int,
    command: str,
    *,
    gain: float,
    change_at_s: float,
    after_s: float,
    silent_s: float,
    balanced_ticks: int,
    amplitude_V: float,
    square_period_s: float,
) -> dict[str, Any]:
    """The change and the silent run of one seed under one command source (module docstring)."""
    from hil.experiments.beam_learning import FixedGain, lqr_gain
    from hil.experiments.lockstep import run_lockstep

    period = config.rig.period_s
    learner_state = None
    rig_seed = seed
    result: dict[str, Any] = {"seed": seed, "command": command}
    if command == "balanced":
        learnt, summary = run_lockstep(
            config, seed=seed, stop_when_balanced=balanced_ticks, max_failures=3000
        )
        result["learning"] = {"balanced": summary["balanced"], "failures": summary["failures"]}
        if not summary["balanced"]:
            result.update(change=None, silent=None)
            return result
        learner_state = learnt.rig.learner.state_dict()
        rig_seed = seed + 1_000_003  # a fresh rig for the learnt controller, as for Fig. 13

    def fixed() -> Learner | None:
        if command == "lqr":
            return FixedGain(lqr_gain(config), config.task.action_gain_V)
        if command == "square":
            return SquareWave(amplitude_V, square_period_s, period, config.task.action_gain_V)
        return None

    def one(cfg: HilConfig, duration_s: float, at_s: float | None = None) -> dict[str, Any]:
        return _watch(
            cfg,
            seed=seed,
            rig_seed=rig_seed,
            learner=fixed(),
            learner_state=learner_state,
            duration_s=duration_s,
            change_at_s=at_s,
        )

    change = one(with_gain_change(config, change_at_s, gain), change_at_s + after_s, change_at_s)
    drifts = [e for e in change["events"] if e["kind"] == "model_drift"]
    before = [e for e in drifts if e["t"] < change_at_s]
    after = [e for e in drifts if e["t"] >= change_at_s]
    change["false_alarms"] = len(before)
    change["latency_s"] = round(after[0]["t"] - change_at_s, 3) if after else None
    change["channel"] = after[0]["channel"] if after else None
    silent = one(config, silent_s)
    silent["false_alarms"] = sum(e["kind"] == "model_drift" for e in silent["events"])
    result.update(change=change, silent=silent)
    return result


def _latency_or_inf(change: dict[str, Any] | None) -> float | None:
    """A run's latency for the progress's median: inf if it did not fire, None if it did not run."""
    if change is None:
        return None
    return math.inf if change["latency_s"] is None else float(change["latency_s"])


def _median_latency(rows: list[dict[str, Any]]) -> float | None:
    """The median latency over seeds, a seed that did not fire counting as slower than all."""
    ranked = [math.inf if r["change"]["latency_s"] is None else r["change"]["latency_s"] for r in rows]
    if not ranked:
        return None
    m = statistics.median(ranked)
    return m if math.isfinite(m) else None


def _seeds(text: str) -> list[int]:
    """``A-B``, ``A`` or ``1,4,7`` as those seeds, for argparse."""
    from hil.experiments.executor import SeamError, parse_seeds

    try:
        return parse_seeds(text, bare="seed")
    except SeamError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--seeds: ")) from None


def _commands(text: str) -> list[str]:
    """A comma-separated list of :data:`COMMANDS`, for argparse."""
    commands = [c for c in text.split(",") if c]
    unknown = [c for c in commands if c not in COMMANDS]
    if unknown or not commands:
        known = ", ".join(COMMANDS)
        raise argparse.ArgumentTypeError(f"unknown {', '.join(unknown) or repr(text)} (known: {known})")
    return commands


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment drift-watch`` sub-parser."""
    parser.add_argument("--config", type=Path, default=Path("deploy/beam-sim.toml"), help="rig config")
    parser.add_argument("--seeds", type=_seeds, default="0-4", metavar="A-B", help="seeds A..B (default 0-4)")
    parser.add_argument(
        "--commands",
        type=_commands,
        default=",".join(COMMANDS),
        help=f"comma-separated of {', '.join(COMMANDS)} (default all)",
    )
    parser.add_argument("--gain", type=float, default=1.3, help="the motor gain's factor (default 1.3)")
    parser.add_argument("--change-at", type=float, default=60.0, metavar="S", help="when it changes, s")
    parser.add_argument("--after", type=float, default=30.0, metavar="S", help="run on after it, s")
    parser.add_argument("--silent", type=float, default=600.0, metavar="S", help="the unchanged run, s")
    parser.add_argument(
        "--balanced-ticks", type=int, default=6000, metavar="N", help="balanced: learnt for N"
    )
    parser.add_argument("--amplitude", type=float, default=10.0, metavar="V", help="square: amplitude, V")
    parser.add_argument(
        "--square-period", type=float, default=0.6, metavar="S", help="square: period, s (default 0.6)"
    )
    parser.add_argument("--jobs", type=int, default=2, help="parallel runs of the default executor (2)")
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    from hil.experiments.executor import add_arguments as add_executor_arguments

    add_executor_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0, 1 if a run raised).

    Raises:
        SeamError: for a bad ``--executor``, or ``--resume`` on another run's results.
    """
    from hil.common.files import write_json_atomic
    from hil.config import load_config

    config = load_config(args.config)
    commands: list[str] = args.commands
    seeds: list[int] = args.seeds
    options = {
        "gain": args.gain,
        "change_at_s": args.change_at,
        "after_s": args.after,
        "silent_s": args.silent,
        "balanced_ticks": args.balanced_ticks,
        "amplitude_V": args.amplitude,
        "square_period_s": args.square_period,
    }
    from hil.experiments.executor import Unit, file_sha256, run_units, seam_from_args

    spec, results = seam_from_args(args, "drift-watch", args.summary, max(1, args.jobs))
    units = [
        Unit(f"{seed}/{c}", seed, functools.partial(run_seed, config, seed, c, **options))
        for c in commands
        for seed in seeds
    ]

    def line(_key: str, r: dict[str, Any]) -> str:
        change, silent = r["change"], r["silent"]
        if change is None:
            return "did not balance"
        return (
            f"latency {change['latency_s']} s ({change['channel']}), false alarms "
            f"{change['false_alarms']} before the change, {silent['false_alarms']} in {args.silent:g} s "
            f"unchanged; peak NIS/bound {silent['peak_nis_over_bound']}"
        )

    finished = run_units(
        "drift-watch",
        units,
        {"config": str(args.config), "config_sha256": file_sha256(Path(args.config)), **options},
        executor=spec,
        results=results,
        resume=args.resume,
        quiet=getattr(args, "quiet", False),
        metric=lambda r: _latency_or_inf(r["change"]),
        metric_name="latency s",
        describe=line,
    )
    if finished.errors:  # the medians need every run
        print(f"drift-watch: {finished.error_line()}", file=sys.stderr)
        return 1
    rows = {(c, s): finished.results[f"{s}/{c}"] for c in commands for s in seeds}
    per_command = {}
    for c in commands:
        ordered = [rows[(c, s)] for s in seeds]
        ran = [r for r in ordered if r["change"] is not None]
        per_command[c] = {
            "median_latency_s": _median_latency(ran),
            "fired": sum(r["change"]["latency_s"] is not None for r in ran),
            "within_10_s": sum(
                r["change"]["latency_s"] is not None and r["change"]["latency_s"] <= 10.0 for r in ran
            ),
            "runs": len(ran),
            "false_alarms_before_change": sum(r["change"]["false_alarms"] for r in ran),
            "false_alarms_silent": sum(r["silent"]["false_alarms"] for r in ran),
        }
    summary = {
        "experiment": "drift-watch",
        "config": str(args.config),
        "seeds": seeds,
        **options,
        "per_command": per_command,
        "per_seed": [rows[(c, s)] for c in commands for s in seeds],
    }
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    for c, m in per_command.items():
        print(
            f"drift-watch {c}: median latency {m['median_latency_s']} s, fired {m['fired']}/{m['runs']} "
            f"({m['within_10_s']} within 10 s), false alarms {m['false_alarms_before_change']} before the "
            f"change and {m['false_alarms_silent']} in the unchanged runs",
            file=sys.stderr,
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="drift-watch", description=__doc__)
    add_arguments(parser)
    from hil.experiments.executor import one_line_errors

    with one_line_errors("drift-watch"):
        return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
