"""The ``hil`` command line.

    hil run CONFIG [--lockstep] [--seed N] [--ticks N | --duration S] [--stop-when-balanced N]
                   [--max-failures N] [--fresh | --resume] [--summary PATH] [--record-can FILE]
                   [--quiet | --progress-every S]
    hil emulate CONFIG --transport can:slcan:pty|can:INTERFACE:CHANNEL|serial:pty|serial:PATH
                   [--link PATH] [--fault KIND[:k=v,...]] [--duration S] [--summary PATH] [--echo]
    hil teach CONFIG --out DIR [--seed N] [--trials N]
    hil rules CHECKPOINT [--threshold C]
    hil kernels [--quiet]
    hil experiment beam-learning --seeds N [--first-seed S] [--filter kalman|differencing] [--learner KIND]
                   [--baseline open-loop|untrained|search-only|lqr] --summary PATH --plots DIR
                   [--config PATH] [--jobs N]
    hil experiment faults [--rows A,B] [--quick] [--json PATH] | --soak S [--every S]
    hil experiment drift-watch [--seeds A-B] [--commands learner,balanced,lqr,square] [--gain F]
                   [--change-at S] [--after S] [--silent S] [--summary PATH] [--jobs N]
    hil experiment ppo-beam [--seed N] [--max-steps N] [--json PATH]   (the optional 'ppo' extra)
    hil experiment peg-learning [--seeds N] [--first-seed S] [--trials 800] [--controllers A,B]
                   [--variant NAME] [--baselines-window-only] [--jobs N] [--summary PATH] [--plots DIR]
    hil experiment snake-headlift [--seed N] [--episodes 500] [--summary PATH] [--plots DIR]
    hil experiment beam-crosscheck [--seed N] [--summary PATH] [--plots DIR]
    hil experiment core-equivalence [--config PATH] [--seeds 0-9] [--ticks N | --duration S]
    hil experiment gripper-sensor-failure [--seed N | --seeds A-B] [--tests N] [--offsets MN,...]
                   --summary PATH [--plots DIR]
    hil monitor [--connect ENDPOINT] [--mode peer|client] [--json] [RIG ...]
    hil fleet status|estop|clear|learning [--on|--off] [--rigs SEL] [--token-file F | --token-dir D]
                   [--connect ENDPOINT] [--timeout S] [--json]
    hil router [--listen ENDPOINT] [--config FILE.json5]
    hil record [--connect ENDPOINT] --out FILE.mcap [--duration S]
    hil plot FILE.mcap --out DIR
    hil tune CONFIG --param KEY=DIST [--param ...] [--samples N] [--seeds A-B] [--held-out A-B]
                   [--executor ray[:ADDRESS]] [--out BEST.toml] [--report PATH.json] [--plot PATH.png]
    hil replay run CONFIG --out OUT.mcap [--recording FILE.mcap] [--seed N] [--checkpoint FILE]
    hil replay diff A.mcap B.mcap [--tol 1e-9] [--rig ID]
    hil bench [--json PATH] [--duration S] [--periods 17,50] [--sched-fifo PRIO] [--cpu N]
              [--only learners,realtime_ratio] [--plot PATH]
    hil bench wire-roundtrip [--transport slcan-pty|udp-multicast|serial-pty] [--n N] [--summary PATH]

Exit codes: 0 done, 1 runtime error (backend, checkpoint), 2 bad config, recording or usage, 130
interrupted before the loop started.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from hil.cli.common import EXIT_CONFIG, EXIT_ERROR, EXIT_OK, EXTRA_OF_MODULE
from hil.cli.parser import build_parser
from hil.common.errors import ConfigError, HilError, RecordingError, SeamError

__all__ = ["build_parser", "entry", "main"]


def entry() -> NoReturn:
    """The ``hil`` console script: :func:`main`, then exit without racing Zenoh's threads.

    Zenoh's runtime threads outlive ``session.close()``; when the interpreter finalises while one
    of them calls back into Python, glibc aborts the process ("FATAL: exception not rethrown",
    SIGABRT, exit status 134): measured on ``hil run deploy/gripper-sim.toml --duration 2``, 6 of 60
    runs with telemetry, 0 of 60 without. Everything hil writes is on disk by the time ``main``
    returns (checkpoints and summaries are fsynced and renamed), so once Zenoh was loaded the
    process flushes its streams and leaves with ``os._exit``, skipping only the finalisation.
    """
    code = main()
    if "zenoh" in sys.modules:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe: nothing to say
                stream.flush()
        os._exit(code)
    sys.exit(code)


def _excite(args: argparse.Namespace) -> int:
    """``hil experiment excite``: ``hil run`` with the identification signal as the command source."""
    from hil.cli.run import cmd_run
    from hil.config import load_config
    from hil.experiments.excite import signal_from_args

    if args.duration is None and args.ticks is None:
        print("hil: experiment excite needs --duration S or --ticks N", file=sys.stderr)
        return EXIT_CONFIG
    period = load_config(args.config).rig.period_s
    try:
        signal = signal_from_args(args, period)
    except ValueError as exc:
        print(f"hil: experiment excite: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    return cmd_run(args, command_source=signal)


def main(argv: Sequence[str] | None = None) -> int:
    """The ``hil`` command line, in-process (tests call it). Returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # plain `hil`: what it can do, not a usage error
        parser.print_help()
        return EXIT_OK
    from hil.core import numerics

    if numerics.env_problem() is not None:
        print(f"hil: error: {numerics.env_problem()}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        if args.command == "run":
            from hil.cli.run import cmd_run

            return cmd_run(args)
        if args.command == "rules":
            from hil.cli.rules import cmd_rules

            return cmd_rules(args)
        if args.command == "teach":
            from hil.cli.rules import cmd_teach

            return cmd_teach(args)
        if args.command == "emulate":
            from hil.cli.emulate import cmd_emulate

            return cmd_emulate(args)
        if args.command == "command":
            from hil.telemetry import remote_command as _rc

            return _rc.run(args)
        if args.command == "monitor":
            from hil.telemetry import monitor

            return monitor.run(args)
        if args.command == "fleet":
            from hil.telemetry import fleet

            return fleet.run(args)
        if args.command == "router":
            from hil.telemetry import router

            return router.run(args)
        if args.command == "record":
            from hil.telemetry import record

            return record.run(args)
        if args.command == "identify":
            from hil.experiments.identify import command as identify

            return identify.run(args)
        if args.command == "tune":
            from hil.experiments import tune

            return tune.run(args)
        if args.command == "replay":
            from hil.cli import replay

            return replay.run(args)
        if args.command == "kernels":
            from hil.cli import kernels

            return kernels.run(args)
        if args.command == "plot":
            from hil.telemetry import plot_mcap

            return plot_mcap.run(args)
        if args.command == "bench" and args.bench == "wire-roundtrip":
            from hil.experiments.wire_roundtrip import cmd_wire_roundtrip

            return cmd_wire_roundtrip(args)
        if args.command == "bench":
            from hil.experiments import bench as bench_all

            return bench_all.run(args)
        if args.command == "experiment" and args.experiment == "excite":
            return _excite(args)
        if args.command == "experiment" and args.experiment == "beam-learning":
            from hil.experiments.beam_learning import cmd_beam_learning

            return cmd_beam_learning(args)
        if args.command == "experiment" and args.experiment == "snake-headlift":
            from hil.experiments import snake_headlift

            return snake_headlift.run(args)
        if args.command == "experiment" and args.experiment == "core-equivalence":
            from hil.experiments import core_equivalence

            return core_equivalence.run(args)
        if args.command == "experiment" and args.experiment == "faults":
            from hil.experiments import faults

            return faults.run(args)
        if args.command == "experiment" and args.experiment == "drift-watch":
            from hil.experiments import drift_watch

            return drift_watch.run(args)
        if args.command == "experiment" and args.experiment == "ppo-beam":
            from hil.experiments import ppo_beam

            return ppo_beam.run(args)
        if args.command == "experiment" and args.experiment == "peg-learning":
            from hil.experiments import peg_learning

            return peg_learning.run(args)
        if args.command == "experiment" and args.experiment == "beam-crosscheck":
            from hil.experiments import beam_crosscheck

            return beam_crosscheck.run(args)
        if args.command == "experiment" and args.experiment == "gripper-sensor-failure":
            from hil.experiments.gripper_sensor_failure import cmd_gripper_sensor_failure

            return cmd_gripper_sensor_failure(args)
    except (ConfigError, RecordingError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except SeamError as exc:  # --executor, --seeds or --results refused: one line
        print(f"hil: experiment {getattr(args, 'experiment', '')}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except HilError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except ModuleNotFoundError as exc:
        extra = EXTRA_OF_MODULE.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        what = " ".join(str(w) for w in (args.command, getattr(args, "experiment", None)) if w)
        print(
            f"hil: {what} needs {exc.name}, which comes with the '{extra}' extra: pip install "
            f"'hil[{extra}]' (in a checkout: pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        return EXIT_ERROR
    return EXIT_CONFIG
