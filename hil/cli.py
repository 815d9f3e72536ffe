"""The ``hil`` command line.

    hil run CONFIG [--lockstep] [--seed N] [--ticks N | --duration S] [--stop-when-balanced N]
                   [--max-failures N] [--fresh | --resume] [--summary PATH] [--record-can FILE]
                   [--quiet | --progress-every S]
    hil emulate CONFIG --transport can:slcan:pty|can:INTERFACE:CHANNEL|serial:pty|serial:PATH
                   [--link PATH] [--fault KIND[:k=v,...]] [--duration S] [--summary PATH] [--echo]
    hil teach CONFIG --out DIR [--seed N] [--trials N]
    hil rules CHECKPOINT [--threshold C]
    hil experiment beam-learning --seeds N [--first-seed S] [--filter kalman|differencing] [--learner KIND]
                   [--baseline open-loop|untrained|search-only|lqr] --summary PATH --plots DIR
                   [--config PATH] [--jobs N]
    hil experiment faults [--rows A,B] [--quick] [--json PATH] | --soak S [--every S]
    hil experiment ppo-beam [--seed N] [--max-steps N] [--json PATH]   (the optional 'ppo' extra)
    hil experiment peg-learning [--seeds N] [--first-seed S] [--trials 800] [--controllers A,B]
                   [--variant NAME] [--baselines-window-only] [--jobs N] [--summary PATH] [--plots DIR]
    hil experiment snake-headlift [--seed N] [--episodes 500] [--summary PATH] [--plots DIR]
    hil experiment beam-crosscheck [--seed N] [--summary PATH] [--plots DIR]
    hil experiment gripper-sensor-failure [--seed N | --seeds A-B] [--tests N] [--offsets MN,...]
                   --summary PATH [--plots DIR]
    hil monitor [--connect ENDPOINT] [--mode peer|client] [--json] [RIG ...]
    hil router [--listen ENDPOINT] [--config FILE.json5]
    hil record [--connect ENDPOINT] --out FILE.mcap [--duration S]
    hil plot FILE.mcap --out DIR
    hil bench [--json PATH] [--duration S] [--periods 17,50] [--sched-fifo PRIO] [--cpu N]
    hil bench wire-roundtrip [--transport slcan-pty|udp-multicast|serial-pty] [--n N] [--summary PATH]

Exit codes: 0 done, 1 runtime error (backend, checkpoint), 2 bad config or usage, 130 interrupted
before the loop started.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import resource
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from hil.common.errors import ConfigError, HilError
from hil.common.files import write_json_atomic

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2

#: Modules that come with an optional extra of the distribution, not with the daemon's dependencies.
EXTRA_OF_MODULE = {"pybullet": "bullet", "pybullet_data": "bullet", "gymnasium": "gym"}


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop learning control service.")
    parser.add_argument("--version", action="version", version=f"hil {_version()}")
    sub = parser.add_subparsers(dest="command")

    run = sub.add_parser("run", help="run a rig from its config file")
    run.add_argument("config", type=Path, help="rig config (TOML), e.g. deploy/beam-sim.toml")
    run.add_argument(
        "--lockstep", action="store_true", help="virtual time, as fast as the CPU allows (simulated backends)"
    )
    run.add_argument(
        "--seed", type=int, default=0, help="seed of the simulated rig and the learner (default 0)"
    )
    limit = run.add_mutually_exclusive_group()
    limit.add_argument("--ticks", type=_positive_int, help="stop after N ticks")
    limit.add_argument(
        "--duration", type=_positive_float, metavar="S", help="stop after S seconds of loop time"
    )
    run.add_argument(
        "--stop-when-balanced", type=_positive_int, metavar="N", help="stop after N ticks without a failure"
    )
    run.add_argument("--max-failures", type=_positive_int, metavar="N", help="stop after N failures")
    fresh = run.add_mutually_exclusive_group()
    fresh.add_argument(
        "--fresh", action="store_true", help="start learning from scratch (old checkpoints are archived)"
    )
    fresh.add_argument(
        "--resume", action="store_true", help="in lockstep, continue from this seed's checkpoint"
    )
    run.add_argument("--summary", type=Path, metavar="PATH", help="write the run summary JSON here")
    run.add_argument(
        "--record-can",
        type=Path,
        metavar="FILE",
        help="record every CAN frame received and sent (.blf, .asc, .log, .csv: python-can's Logger)",
    )
    run.add_argument("--quiet", action="store_true", help="no progress line")
    run.add_argument(
        "--progress-every",
        type=_positive_float,
        metavar="S",
        help="seconds between progress lines (default 0.5, redrawn in place, on a terminal; 5 as plain "
        "lines otherwise)",
    )
    tel = run.add_mutually_exclusive_group()
    tel.add_argument("--no-telemetry", action="store_true", help="do not publish over Zenoh")
    tel.add_argument("--telemetry", action="store_true", help="publish over Zenoh in lockstep too")
    run.add_argument("--no-api", action="store_true", help="no HTTP API and dashboard")
    run.add_argument(
        "--sched-fifo",
        type=int,
        metavar="PRIO",
        help="SCHED_FIFO priority 1-99 of the loop thread (overrides [realtime] sched_fifo_priority; 0: off)",
    )
    run.add_argument(
        "--cpu",
        type=lambda s: tuple(int(c) for c in s.split(",") if c),
        metavar="LIST",
        help="CPUs the loop thread runs on, e.g. 1 or 0,1 (overrides [realtime] cpu_affinity)",
    )
    run.add_argument(
        "--token-file",
        type=Path,
        metavar="PATH",
        help="the command token (mode 0600); overrides [telemetry] token_file",
    )

    teach = sub.add_parser(
        "teach", help="record the scripted teacher's dataset and train the rules (seed 001)"
    )
    teach.add_argument("config", type=Path, help="a gripper rig config, e.g. deploy/gripper-sim.toml")
    teach.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="writes dataset.npz and rules.npz"
    )
    teach.add_argument("--seed", type=int, default=0)
    teach.add_argument("--trials", type=_positive_int, default=15, help="good trials to keep (default 15)")
    teach.add_argument("--max-epochs", type=_positive_int, default=60, help="back-propagation epochs at most")
    teach.add_argument(
        "--teacher", choices=("band", "minimum-force"), default="band", help="the scripted teacher"
    )

    rules = sub.add_parser("rules", help="print a neurofuzzy rule base as seed 001's Table 1")
    rules.add_argument("checkpoint", type=Path, help="a checkpoint file, or a directory (its newest)")
    rules.add_argument("--threshold", type=float, default=0.05, help="hide confidences below this")
    rules.add_argument(
        "--config", type=Path, help="for a rules.npz of hil teach: the rig config whose term centres it used"
    )

    exp = sub.add_parser("experiment", help="reproduce a paper's experiment")
    exp_sub = exp.add_subparsers(dest="experiment", required=True)
    bl = exp_sub.add_parser("beam-learning", help="seed 000 Figs. 12 and 13 over several seeds, in lockstep")
    bl.add_argument("--seeds", type=_positive_int, default=10, help="number of seeds, S..S+N-1 (default 10)")
    bl.add_argument(
        "--first-seed", type=int, default=0, help="first seed (default 0; 0-9 tune, 10-19 are held out)"
    )
    bl.add_argument("--config", type=Path, default=Path("deploy/beam-sim.toml"), help="rig config")
    bl.add_argument("--filter", choices=("kalman", "differencing"), help="override the config's estimator")
    bl.add_argument("--learner", choices=("srv-boxes", "ase-ace"), help="override the config's learner")
    bl.add_argument(
        "--baseline",
        choices=("open-loop", "untrained", "search-only", "lqr"),
        help="a controller that does not learn, in the same world: 0 V, the learner with rates 0, "
        "with only the critic learning (its search without the actor's learning), or LQR on the "
        "filter's model",
    )
    bl.add_argument("--stop-when-balanced", type=_positive_int, default=12000, metavar="N")
    bl.add_argument("--max-failures", type=_positive_int, default=3000, metavar="N")
    bl.add_argument("--summary", type=Path, required=True, metavar="PATH", help="summary JSON")
    bl.add_argument("--plots", type=Path, metavar="DIR", help="write fig12.png and fig13.png here")
    bl.add_argument("--jobs", type=_positive_int, default=min(2, os.cpu_count() or 1), help="parallel seeds")
    bl.add_argument("--quiet", action="store_true")
    em = sub.add_parser(
        "emulate",
        help="run a simulated rig in real time behind the real wire (CAN or serial), speaking its ICD",
        description="Runs the rig of CONFIG (a simulated backend) in real time as firmware would: sensor "
        "frames, heartbeat, the 200 ms command watchdog. Prints the port to connect to.",
    )
    em.add_argument("config", type=Path, help="rig config with a simulated backend (deploy/beam-sim.toml)")
    em.add_argument(
        "--transport",
        required=True,
        help="can:slcan:pty | can:INTERFACE:CHANNEL (can:udp_multicast:239.74.163.2) | serial:pty | "
        "serial:PATH",
    )
    em.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:k=v,...]",
        help="silence | unplug | frame_loss | corrupt_crc | repeat_counter | stuck, with start=S, "
        "duration=S, p=P, sensor=NAME (e.g. silence:start=2,duration=1); repeatable",
    )
    em.add_argument(
        "--link", type=Path, help="make this symlink to the pty (a stable name, like a udev rule)"
    )
    em.add_argument(
        "--bus-option", action="append", default=[], metavar="KEY=VALUE", help="python-can Bus option"
    )
    em.add_argument("--dbc", type=Path, help="CAN database (default deploy/beam.dbc)")
    em.add_argument("--seed", type=int, default=0)
    em.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    em.add_argument("--summary", type=Path, metavar="PATH", help="write what the firmware saw here on exit")
    em.add_argument(
        "--echo",
        action="store_true",
        help="answer each valid command with one sensor frame and send no periodic ones (for benchmarks)",
    )
    from hil.telemetry import monitor, plot_mcap, record, remote_command, router

    rc = sub.add_parser("command", help="send one signed remote command over Zenoh and check the answer")
    remote_command.add_arguments(rc)
    mon = sub.add_parser("monitor", help="watch rigs' telemetry over Zenoh (live table, or --json lines)")
    monitor.add_arguments(mon)
    rt = sub.add_parser("router", help="run a Zenoh router (for sites without zenohd)")
    router.add_arguments(rt)
    rec = sub.add_parser("record", help="record every hil/** key to MCAP (Foxglove opens it)")
    record.add_arguments(rec)
    plot = sub.add_parser("plot", help="draw learning curves and time series from an MCAP recording")
    plot_mcap.add_arguments(plot)
    bench = sub.add_parser(
        "bench",
        help="measure the product's own numbers (docs/BENCHMARKS.md)",
        description="Without a sub-command: every benchmark in one run (loops, compute, lockstep, "
        "Zenoh, wire); see hil/experiments/bench.py.",
    )
    from hil.experiments import bench as bench_all

    bench_all.add_arguments(bench)
    bench_sub = bench.add_subparsers(dest="bench", required=False)
    wr = bench_sub.add_parser(
        "wire-roundtrip", help="command-to-sensor round trip over slcan-pty, udp-multicast and serial-pty"
    )
    wr.add_argument(
        "--transport",
        action="append",
        choices=("slcan-pty", "udp-multicast", "serial-pty"),
        help="repeatable; default all three (udp-multicast needs a network namespace: make bench-wire)",
    )
    wr.add_argument("--n", type=_positive_int, default=2000, help="round trips per transport")
    wr.add_argument("--summary", type=Path, metavar="PATH")
    from hil.experiments import beam_crosscheck, faults, peg_learning, ppo_beam, snake_headlift

    bc = exp_sub.add_parser(
        "beam-crosscheck", help="the analytic and the pybullet beam under the same commands: how far apart"
    )
    beam_crosscheck.add_arguments(bc)
    fm = exp_sub.add_parser(
        "faults", help="the fault matrix (every row: safe commands, checkpoints intact), or --soak"
    )
    faults.add_arguments(fm)
    pb = exp_sub.add_parser(
        "ppo-beam", help="stable-baselines3 PPO on the simulated beam (optional 'ppo' extra), for comparison"
    )
    ppo_beam.add_arguments(pb)
    pl = exp_sub.add_parser(
        "peg-learning", help="seed 000 Fig. 7: the SRV network on the pybullet peg-in-hole, beside baselines"
    )
    peg_learning.add_arguments(pl)
    sh = exp_sub.add_parser(
        "snake-headlift", help="seed 002: CACLA with an RBF network lifts the PIKo's head"
    )
    snake_headlift.add_arguments(sh)
    gs = exp_sub.add_parser("gripper-sensor-failure", help="seed 001 Figs. 9-12: the force-sensor failure")
    gs.add_argument("--seed", type=int, default=0, help="seed of the teacher, the tests and the learners")
    gs.add_argument("--seeds", metavar="A-B", help="several seeds (10-19, or 1,4,7): per seed and medians")
    gs.add_argument(
        "--offsets", metavar="MN,...", help="also sweep the supervised rules' drops over these force offsets"
    )
    gs.add_argument("--tests", type=_positive_int, default=10, help="tests per learner (default 10)")
    gs.add_argument("--interactions", type=_positive_int, default=8, help="interactions per test (default 8)")
    gs.add_argument("--interaction-s", type=_positive_float, default=6.0, help="length of one interaction, s")
    gs.add_argument("--config", type=Path, default=Path("deploy/gripper-sim.toml"), help="rig config")
    gs.add_argument(
        "--teacher",
        choices=("band", "minimum-force"),
        default="band",
        help="the scripted teacher: a fixed hold band, or the operator who seeks the minimum force",
    )
    gs.add_argument("--summary", type=Path, required=True, metavar="PATH", help="summary JSON")
    gs.add_argument("--plots", type=Path, metavar="DIR", help="write fig9..fig12 PNGs here")
    gs.add_argument("--quiet", action="store_true")
    return parser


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


def _version() -> str:
    """The installed distribution's version (``unknown`` when run from a tree that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hil")
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    """The ``hil`` command line, in-process (tests call it). Returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # plain `hil`: what it can do, not a usage error
        parser.print_help()
        return EXIT_OK
    try:
        if args.command == "run":
            return cmd_run(args)
        if args.command == "rules":
            return cmd_rules(args)
        if args.command == "teach":
            return cmd_teach(args)
        if args.command == "emulate":
            return cmd_emulate(args)
        if args.command == "command":
            from hil.telemetry import remote_command as _rc

            return _rc.run(args)
        if args.command == "monitor":
            from hil.telemetry import monitor

            return monitor.run(args)
        if args.command == "router":
            from hil.telemetry import router

            return router.run(args)
        if args.command == "record":
            from hil.telemetry import record

            return record.run(args)
        if args.command == "plot":
            from hil.telemetry import plot_mcap

            return plot_mcap.run(args)
        if args.command == "bench" and args.bench == "wire-roundtrip":
            from hil.experiments.wire_roundtrip import cmd_wire_roundtrip

            return cmd_wire_roundtrip(args)
        if args.command == "bench":
            from hil.experiments import bench as bench_all

            return bench_all.run(args)
        if args.command == "experiment" and args.experiment == "beam-learning":
            from hil.experiments.beam_learning import cmd_beam_learning

            return cmd_beam_learning(args)
        if args.command == "experiment" and args.experiment == "snake-headlift":
            from hil.experiments import snake_headlift

            return snake_headlift.run(args)
        if args.command == "experiment" and args.experiment == "faults":
            from hil.experiments import faults

            return faults.run(args)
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
    except ConfigError as exc:
        print(f"hil: {exc}", file=sys.stderr)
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


def cmd_run(args: argparse.Namespace) -> int:
    from hil.config import load_config
    from hil.core.clock import VirtualClock
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session
    from hil.service.realtime import SlackCollector, SpinClock, apply_realtime

    config = load_config(args.config)
    if args.sched_fifo is not None or args.cpu is not None:
        if args.sched_fifo is not None and not 0 <= args.sched_fifo <= 99:
            raise ConfigError(args.config, "realtime.sched_fifo_priority", "--sched-fifo must be 0-99")
        rt = config.realtime
        rt = dataclasses.replace(
            rt,
            sched_fifo_priority=rt.sched_fifo_priority if args.sched_fifo is None else args.sched_fifo,
            cpu_affinity=rt.cpu_affinity if args.cpu is None else args.cpu,
        )
        config = dataclasses.replace(config, realtime=rt)
    # The command token first: a bad token file is a config error, found before anything is touched.
    from hil.telemetry.publisher import read_token, token_from_config

    token = (
        read_token(args.token_file) if args.token_file is not None else token_from_config(config.telemetry)
    )
    spin = None if args.lockstep else SpinClock(config.realtime.spin_us * 1e-6)
    clock = VirtualClock() if spin is None else spin
    backend_options: dict[str, Any] = {}
    if args.record_can is not None:
        if config.backend.kind != "can":
            raise ConfigError(args.config, "backend.kind", "--record-can needs a CAN backend")
        import can

        args.record_can.parent.mkdir(parents=True, exist_ok=True)
        try:
            backend_options["recorder"] = can.Logger(args.record_can)
        except ValueError as exc:  # an extension python-can has no writer for
            print(f"hil: --record-can: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    try:
        rig = build_rig(
            config, clock=clock, seed=args.seed, lockstep=args.lockstep, backend_options=backend_options
        )
    except ValueError as exc:  # a rule base or dataset named by the config is missing or wrong
        raise ConfigError(args.config, "learner", str(exc)) from exc
    if args.lockstep and not rig.simulated:
        raise ConfigError(args.config, "backend.kind", "--lockstep needs a simulated backend")
    checkpoint_dir = config.checkpoint.path(config.rig.id)
    if args.lockstep:
        # A lockstep run is a reproducible experiment: it keeps its own checkpoints per seed and
        # starts fresh unless asked to resume, so that "same seed, same summary" holds.
        checkpoint_dir = checkpoint_dir / f"lockstep-seed{args.seed}"
        resume = bool(args.resume)
    else:
        resume = not args.fresh
    if args.fresh:
        archived = archive_checkpoints(checkpoint_dir)
        if archived is not None:
            print(f"hil: --fresh: previous checkpoints moved to {archived}", file=sys.stderr)
    progress = None if args.quiet else sys.stderr
    options = RunOptions(
        seed=args.seed,
        lockstep=args.lockstep,
        max_ticks=args.ticks,
        duration_s=args.duration,
        stop_when_balanced=args.stop_when_balanced,
        max_failures=args.max_failures,
        resume=resume,
        progress=progress,
        progress_every_s=args.progress_every,
        announce=sys.stderr,
    )
    from hil.core.control import LiveFeed
    from hil.service.sdnotify import SystemdNotifier

    telemetry = None
    if config.telemetry.enabled and not args.no_telemetry and (args.telemetry or not args.lockstep):
        from hil.telemetry.publisher import Telemetry
        from hil.telemetry.zenoh_tools import listen_problem

        if config.telemetry.mode == "peer":
            for endpoint in config.telemetry.listen:
                problem = listen_problem(endpoint)
                if problem is not None:  # fail closed: the remote e-stop path would not be there
                    rig.learner.close()
                    print(
                        f"hil: {args.config}: telemetry.listen: {problem}; free it, give this rig an "
                        'endpoint of its own ([telemetry] listen = ["tcp/127.0.0.1:PORT"]) or set '
                        "[telemetry] enabled = false",
                        file=sys.stderr,
                    )
                    return EXIT_CONFIG
        telemetry = Telemetry(config.telemetry, config.rig.id, token=token)
    # The live feed serves the dashboard, which lockstep runs never start: no per-tick copy there.
    feed = None if args.lockstep else LiveFeed(sensor_names=tuple(c.name for c in rig.backend.spec.sensors))
    notifier = SystemdNotifier()
    session = Session(
        rig, clock, options, checkpoint_dir=checkpoint_dir, telemetry=telemetry, feed=feed, notifier=notifier
    )
    if telemetry is not None:
        telemetry.stats_provider = session.telemetry_stats
        telemetry.status_provider = session.telemetry_status
        telemetry.start()
    api = None
    if config.api.enabled and not args.no_api and not args.lockstep:
        from hil.service.api import ApiServer

        api = ApiServer(session, token, config.api.host, config.api.port)
        try:
            api.start()
        except (OSError, RuntimeError) as exc:
            # Fail closed: a squatter on the port would answer e-stops "ok" and collect the token.
            # Nothing has been driven yet (the backend opens in session.run).
            if telemetry is not None:
                telemetry.close()
            rig.learner.close()
            reason = os.strerror(exc.errno) if isinstance(exc, OSError) and exc.errno else str(exc)
            print(
                f"hil: {args.config}: api.port: cannot serve the HTTP API on {config.api.host}:"
                f"{config.api.port}: {reason}; free the port, give this rig a port of its own ([api] port "
                "= N, or 0 for any free one) or set [api] enabled = false",
                file=sys.stderr,
            )
            return EXIT_CONFIG
        else:
            print(f"hil: {config.rig.id}: dashboard and API on {api.url}/", file=sys.stderr, flush=True)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        session.stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    realtime, collector = None, None
    faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_majflt
    if spin is not None:  # not --lockstep
        # Here, on the loop's thread, after the telemetry and HTTP threads exist: they stay SCHED_OTHER.
        realtime = apply_realtime(config.realtime)
        for line in realtime.warnings:
            print(f"hil: warning: realtime: {line}", file=sys.stderr, flush=True)
        if config.realtime.spin_needs_realtime and not realtime.realtime_policy:
            spin.spin_s = 0.0  # see RealtimeConfig.spin_needs_realtime
        if config.realtime.gc_freeze:
            collector = SlackCollector(config.realtime.gc_slack_us * 1e-6, clock.now)
            session.loop.on_slack = collector
    try:
        summary = session.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if collector is not None:
            collector.close()
        if api is not None:
            api.stop()
        if telemetry is not None:
            telemetry.close()
        notifier.close()
    if realtime is not None and spin is not None:  # (both or neither)
        summary["realtime"] = {
            **realtime.to_dict(),
            "spin_us": round(spin.spin_s * 1e6, 3),
            "gc": collector.stats() if collector is not None else None,
            # Pages read back from disk during the run (evicted code or data): each one is a stall
            # of milliseconds; mlockall keeps them resident.
            "major_page_faults": resource.getrusage(resource.RUSAGE_SELF).ru_majflt - faults_before,
        }
    if telemetry is not None:
        summary["telemetry"] = telemetry.stats()
        if not telemetry.stats()["published"]:
            print(f"hil: warning: telemetry published nothing ({telemetry.last_error})", file=sys.stderr)
    summary_failed = False
    if args.summary is not None:
        try:
            write_json_atomic(args.summary, summary)
        except OSError as exc:  # disk full, read-only: one line, and the exit code says it
            why = exc.strerror or str(exc)
            print(f"hil: error: summary not written to {args.summary}: {why}", file=sys.stderr)
            summary_failed = True
    loop = summary["loop"]
    print(
        f"hil: {summary['rig']}: {summary['stop_reason'] or 'stopped'} after {summary['ticks']} ticks, "
        f"{summary['failures']} failures, longest run {summary['longest_run_ticks']} ticks, "
        f"{summary['ticks_per_s']:.0f} ticks/s, compute p99 {loop['compute_us']['p99']} us, "
        f"lateness p99 {loop['lateness_us']['p99']} us, overruns {loop['overruns']}",
        file=sys.stderr,
    )
    return EXIT_OK if summary["fault"] is None and not summary_failed else EXIT_ERROR


def cmd_emulate(args: argparse.Namespace) -> int:
    """``hil emulate``: see :mod:`sim_backends.emulator.runner`."""
    import threading

    from hil.config import load_config
    from sim_backends.emulator import Emulator, EmulatorFault, Transport
    from sim_backends.emulator.runner import DEFAULT_DBC

    config = load_config(args.config)
    try:
        transport = Transport.parse(args.transport)
        faults = tuple(EmulatorFault.parse(f) for f in args.fault)
        options = dict(_key_value(o) for o in args.bus_option)
    except ValueError as exc:
        print(f"hil emulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        emulator = Emulator(
            config,
            transport,
            faults=faults,
            seed=args.seed,
            link=args.link,
            bus_options=options,
            dbc=args.dbc or DEFAULT_DBC,
            config_path=str(args.config),
            echo=args.echo,
        )
    except ValueError as exc:
        print(f"hil emulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    # SIGINT ignored from the start (a background job of a shell script, as in `make emulate`): the
    # firmware outlives a Ctrl-C to the process group until the daemon is gone and SIGTERM comes.
    stops_on = [signal.SIGTERM]
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        stops_on.append(signal.SIGINT)
    previous = {s: signal.signal(s, on_signal) for s in stops_on}
    try:
        summary = emulator.run(duration_s=args.duration, stop=stop, announce=sys.stdout)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    print(
        f"hil emulate: stopped after {summary['ran_s']} s: {summary['sensor_frames']} sensor frames, "
        f"{summary['commands_valid']} valid commands, {summary['commands_rejected']} rejected, "
        f"{summary['watchdog_trips']} watchdog trips",
        file=sys.stderr,
    )
    return EXIT_OK


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not (key and sep):
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def cmd_teach(args: argparse.Namespace) -> int:
    """Record the teacher's labelled dataset and train the supervised rules on it."""
    import numpy as np

    from hil.config import load_config
    from hil.experiments.gripper_sensor_failure import supervised_rules
    from learners.fuzzy import rule_table

    config = load_config(args.config)
    if config.rig.kind != "gripper":
        raise ConfigError(args.config, "rig.kind", "hil teach needs a gripper rig")
    out = supervised_rules(
        config, args.seed, max_epochs=args.max_epochs, trials=args.trials, teacher=args.teacher
    )
    args.out.mkdir(parents=True, exist_ok=True)
    out["dataset"].save(args.out / "dataset.npz")
    np.savez(args.out / "rules.npz", w=out["net"].w)
    train = out["train"]
    print(
        f"hil: {len(out['dataset'].targets)} samples from {out['dataset'].trials_kept} good trials "
        f"(of {out['dataset'].trials_run}); back-propagation {train.epochs} epochs, criterion "
        f"{train.mse_history[-1]:.4f} ({'met' if train.converged else 'not met'}); "
        f"wrote {args.out / 'dataset.npz'} and {args.out / 'rules.npz'}",
        file=sys.stderr,
    )
    for line in rule_table(out["net"]):
        print(line)
    return EXIT_OK


def cmd_rules(args: argparse.Namespace) -> int:
    """Print the learned rule base of a GARIC or hybrid checkpoint (seed 001 Table 1)."""
    from hil.core.checkpoint import CheckpointStore, read_checkpoint
    from learners.fuzzy import NeurofuzzyNetwork

    path: Path = args.checkpoint
    how = (
        "a gripper run with a GARIC or hybrid learner writes checkpoints under its [checkpoint] "
        "directory (hil run deploy/gripper-sim.toml), and hil teach CONFIG --out DIR writes DIR/rules.npz"
    )
    if not path.exists():
        print(f"hil: {path}: no such checkpoint: {how}", file=sys.stderr)
        return EXIT_ERROR
    if path.suffix == ".npz":
        return _print_rules(_teach_rules(path, args.config), path, "hil teach", args.threshold)
    if path.is_dir():
        found = CheckpointStore(path).load_latest()
        if found is None:
            print(f"hil: {path}: no usable checkpoint: {how}", file=sys.stderr)
            return EXIT_ERROR
        payload, info = found
        path = info.path
    else:
        payload = read_checkpoint(path)
    learner = payload.get("learner", {})
    hyper = learner.get("hyper", {})
    arrays = learner.get("arrays", {})
    if "w" in arrays and "slip_centres" not in hyper:
        print(
            f"hil: {path}: {learner.get('kind')} on a fuzzy grid; Table 1 is for the gripper's slip x force",
            file=sys.stderr,
        )
        return EXIT_ERROR
    if "w" not in arrays:
        print(
            f"hil: {path}: learner {learner.get('kind')!r} has no rule base (not GARIC or hybrid)",
            file=sys.stderr,
        )
        return EXIT_ERROR
    net = NeurofuzzyNetwork(
        hyper["slip_centres"], hyper["force_centres"], hyper["output_centres"],
        output_width=float(hyper["output_width"]), weights=arrays["w"],
    )  # fmt: skip
    return _print_rules(net, path, str(learner.get("kind")), args.threshold)


def _teach_rules(path: Path, config: Path | None) -> Any:
    """The rule base in a ``hil teach`` rules.npz, on the term centres of ``config`` (or GARIC's
    defaults, which ``hil teach`` uses unless the config changes them).

    Raises:
        ConfigError: the file holds no ``w`` of the grid's shape, or the config cannot be read.
    """
    import numpy as np

    from hil.config import GARICConfig, load_config
    from learners.fuzzy import NeurofuzzyNetwork

    learner = load_config(config).learner if config is not None else GARICConfig()
    f = learner.fuzzy if isinstance(learner, GARICConfig) else GARICConfig().fuzzy
    try:
        with np.load(path, allow_pickle=False) as data:
            w = np.asarray(data["w"], dtype=float)
        return NeurofuzzyNetwork(
            f.slip_centres_mm_s,
            f.force_centres_mN,
            f.output_centres_V,
            output_width=f.output_width_V,
            weights=w,
        )
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(
            str(path), "w", f"not a rule base of hil teach for these term centres: {exc}"
        ) from exc


def _print_rules(net: Any, path: Path, kind: str, threshold: float) -> int:
    """Print Table 1's grid and rule list; a reader that goes away (``| head``) ends it quietly."""
    from learners.fuzzy import rule_grid, rule_table

    try:
        print(f"# {path} ({kind}): rule confidences >= {threshold}")
        print(rule_grid(net, threshold))
        print()
        for line in rule_table(net, threshold):
            print(line)
        sys.stdout.flush()
    except BrokenPipeError:
        # The reader closed the pipe: point stdout at nothing so the exit flush cannot fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return EXIT_OK


def archive_checkpoints(directory: Path) -> Path | None:
    """Move existing checkpoint files into ``directory/archive-N`` (nothing learned is deleted)."""
    if not directory.is_dir():
        return None
    files = [p for p in directory.iterdir() if p.is_file() and p.suffix == ".ckpt"]
    if not files:
        return None
    n = 1
    while (directory / f"archive-{n}").exists():
        n += 1
    target = directory / f"archive-{n}"
    target.mkdir()
    for p in files:
        p.rename(target / p.name)
    return target


if __name__ == "__main__":
    entry()
