"""The argument parser of every ``hil`` command; a sub-command's own module is imported only when
that sub-command is parsed (or its help asked for), so ``hil --help`` imports none of them."""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil.cli.common import positive_float, positive_int

Fill = Callable[[argparse.ArgumentParser], None]


class LazyParser(argparse.ArgumentParser):
    """An ArgumentParser whose arguments are added on first use: when it parses or formats help.

    ``hil monitor``'s arguments come from :mod:`hil.telemetry.monitor`, which imports Zenoh and
    rich; building every sub-command's parser eagerly made ``hil --help`` import them all (2.6 s).
    """

    def __init__(self, *args: Any, fill: Fill | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._fill = fill

    def _filled(self) -> None:
        fill, self._fill = self._fill, None
        if fill is not None:
            fill(self)

    def parse_known_args(  # type: ignore[override]  # typeshed's overloads: same behaviour
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        self._filled()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._filled()
        return super().format_help()

    def format_usage(self) -> str:
        self._filled()
        return super().format_usage()


def arguments_of(module: str) -> Fill:
    """A filler that adds the arguments ``module.add_arguments`` declares (imported on first use)."""

    def fill(parser: argparse.ArgumentParser) -> None:
        importlib.import_module(module).add_arguments(parser)

    return fill


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``hil run`` (``hil experiment excite`` takes them too: it is a run)."""
    parser.add_argument("config", type=Path, help="rig config (TOML), e.g. deploy/beam-sim.toml")
    parser.add_argument(
        "--lockstep", action="store_true", help="virtual time, as fast as the CPU allows (simulated backends)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the simulated rig and the learner (default 0)"
    )
    parser.add_argument(
        "--core",
        choices=("fast", "reference"),
        help="numerical core of the hot path: fast (the kernels compiled, the default; HIL_CORE) or "
        "reference (the same kernels interpreted; the same results)",
    )
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument("--ticks", type=positive_int, help="stop after N ticks")
    limit.add_argument(
        "--duration", type=positive_float, metavar="S", help="stop after S seconds of loop time"
    )
    parser.add_argument(
        "--stop-when-balanced", type=positive_int, metavar="N", help="stop after N ticks without a failure"
    )
    parser.add_argument("--max-failures", type=positive_int, metavar="N", help="stop after N failures")
    fresh = parser.add_mutually_exclusive_group()
    fresh.add_argument(
        "--fresh", action="store_true", help="start learning from scratch (old checkpoints are archived)"
    )
    fresh.add_argument(
        "--resume", action="store_true", help="in lockstep, continue from this seed's checkpoint"
    )
    fresh.add_argument(
        "--init-from",
        type=Path,
        metavar="CHECKPOINT",
        help="start the learner from another run's checkpoint (a file, or the newest in a folder), e.g. "
        "learned in lockstep on the identified simulator; this rig's own checkpoints are archived",
    )
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the run summary JSON here")
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record every tick, event and the status to MCAP (as hil record writes; hil identify reads it)",
    )
    parser.add_argument(
        "--record-can",
        type=Path,
        metavar="FILE",
        help="record every CAN frame received and sent (.blf, .asc, .log, .csv: python-can's Logger)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument(
        "--progress-every",
        type=positive_float,
        metavar="S",
        help="seconds between progress lines (default 0.5, redrawn in place, on a terminal; 5 as plain "
        "lines otherwise)",
    )
    tel = parser.add_mutually_exclusive_group()
    tel.add_argument("--no-telemetry", action="store_true", help="do not publish over Zenoh")
    tel.add_argument("--telemetry", action="store_true", help="publish over Zenoh in lockstep too")
    parser.add_argument("--no-api", action="store_true", help="no HTTP API and dashboard")
    parser.add_argument(
        "--sched-fifo",
        type=int,
        metavar="PRIO",
        help="SCHED_FIFO priority 1-99 of the loop thread (overrides [realtime] sched_fifo_priority; 0: off)",
    )
    parser.add_argument(
        "--cpu",
        type=lambda s: tuple(int(c) for c in s.split(",") if c),
        metavar="LIST",
        help="CPUs the loop thread runs on, e.g. 1 or 0,1 (overrides [realtime] cpu_affinity)",
    )
    parser.add_argument(
        "--token-file",
        type=Path,
        metavar="PATH",
        help="the command token (mode 0600); overrides [telemetry] token_file",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = LazyParser(prog="hil", description="Hardware-in-the-loop learning control service.")
    parser.add_argument("--version", action="version", version=f"hil {_version()}")
    sub = parser.add_subparsers(dest="command")

    run = sub.add_parser("run", help="run a rig from its config file")
    add_run_arguments(run)

    teach = sub.add_parser(
        "teach", help="record the scripted teacher's dataset and train the rules (seed 001)"
    )
    teach.add_argument("config", type=Path, help="a gripper rig config, e.g. deploy/gripper-sim.toml")
    teach.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="writes dataset.npz and rules.npz"
    )
    teach.add_argument("--seed", type=int, default=0)
    teach.add_argument("--trials", type=positive_int, default=15, help="good trials to keep (default 15)")
    teach.add_argument("--max-epochs", type=positive_int, default=60, help="back-propagation epochs at most")
    teach.add_argument(
        "--teacher", choices=("band", "minimum-force"), default="band", help="the scripted teacher"
    )

    rules = sub.add_parser("rules", help="print a neurofuzzy rule base as seed 001's Table 1")
    rules.add_argument("checkpoint", type=Path, help="a checkpoint file, or a directory (its newest)")
    rules.add_argument("--threshold", type=float, default=0.05, help="hide confidences below this")
    rules.add_argument(
        "--config", type=Path, help="for a rules.npz of hil teach: the rig config whose term centres it used"
    )

    sub.add_parser(
        "kernels",
        help="compile the fast core's kernels now (or load them from numba's cache); make runs it",
        fill=arguments_of("hil.cli.kernels"),
    )

    exp = sub.add_parser("experiment", help="reproduce a paper's experiment")
    exp_sub = exp.add_subparsers(dest="experiment", required=True)
    # --executor, --results, --resume: added on first use (hil --help imports no experiment module).
    bl = exp_sub.add_parser(
        "beam-learning",
        help="seed 000 Figs. 12 and 13 over several seeds, in lockstep",
        fill=arguments_of("hil.experiments.executor"),
    )
    bl.add_argument(
        "--seeds",
        default="10",
        metavar="SEEDS",
        help="0-9, 1,4,7, or a count N: seeds S..S+N-1 from --first-seed (default 10)",
    )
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
    bl.add_argument("--stop-when-balanced", type=positive_int, default=12000, metavar="N")
    bl.add_argument("--max-failures", type=positive_int, default=3000, metavar="N")
    bl.add_argument("--summary", type=Path, required=True, metavar="PATH", help="summary JSON")
    bl.add_argument("--plots", type=Path, metavar="DIR", help="write fig12.png and fig13.png here")
    bl.add_argument(
        "--jobs",
        type=positive_int,
        default=min(2, os.cpu_count() or 1),
        help="parallel seeds of the default executor, and a local Ray's CPUs",
    )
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
    em.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    em.add_argument("--summary", type=Path, metavar="PATH", help="write what the firmware saw here on exit")
    em.add_argument(
        "--echo",
        action="store_true",
        help="answer each valid command with one sensor frame and send no periodic ones (for benchmarks)",
    )
    sub.add_parser(
        "command",
        help="send one signed remote command over Zenoh and check the answer",
        fill=arguments_of("hil.telemetry.remote_command"),
    )
    sub.add_parser(
        "monitor",
        help="watch rigs' telemetry over Zenoh (live table, or --json lines)",
        fill=arguments_of("hil.telemetry.monitor"),
    )
    sub.add_parser(
        "fleet",
        help="status, estop, clear or learning for every rig on Zenoh (signed per rig)",
        fill=arguments_of("hil.telemetry.fleet"),
    )
    sub.add_parser(
        "router",
        help="run a Zenoh router (for sites without zenohd)",
        fill=arguments_of("hil.telemetry.router"),
    )
    sub.add_parser(
        "record",
        help="record every hil/** key to MCAP (Foxglove opens it)",
        fill=arguments_of("hil.telemetry.record"),
    )
    sub.add_parser(
        "identify",
        help="fit a rig's model (motor, ball, sensor offsets, noise) from a recording of its ticks",
        fill=arguments_of("hil.experiments.identify.command"),
    )
    sub.add_parser(
        "tune",
        help="hyper-parameter search on the simulator in lockstep (Ray Tune, ASHA; the 'cluster' extra)",
        description="Trials of CONFIG with the --param keys sampled, each run in lockstep on the tuning "
        "seeds; ASHA stops bad trials after a seed; the best is re-run on held-out seeds (docs/tuning.md).",
        fill=arguments_of("hil.experiments.tune"),
    )
    sub.add_parser(
        "plot",
        help="draw learning curves and time series from an MCAP recording",
        fill=arguments_of("hil.telemetry.plot_mcap"),
    )
    sub.add_parser(
        "replay",
        help="play a recording's readings through a rig's filter, task, learner and safety; compare replays",
        description="hil replay run: a recording's sensor readings, tick by tick and open loop, through "
        'the filter, task, learner and safety supervisor of a config with [backend] kind = "replay". '
        "hil replay diff: two replays or recordings compared tick by tick.",
        fill=arguments_of("hil.cli.replay"),
    )
    bench = sub.add_parser(
        "bench",
        help="measure the product's own numbers (docs/BENCHMARKS.md)",
        description="Without a sub-command: every benchmark in one run (loops, compute, lockstep, "
        "Zenoh, wire, learners, realtime_ratio; --only picks some); see hil/experiments/bench.py.",
        fill=arguments_of("hil.experiments.bench"),
    )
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
    wr.add_argument("--n", type=positive_int, default=2000, help="round trips per transport")
    wr.add_argument("--summary", type=Path, metavar="PATH")
    exp_sub.add_parser(
        "beam-crosscheck",
        help="the analytic and the pybullet beam under the same commands: how far apart",
        fill=arguments_of("hil.experiments.beam_crosscheck"),
    )
    exp_sub.add_parser(
        "core-equivalence",
        help="the fast core against the reference: the same runs, seed by seed (docs/BENCHMARKS.md)",
        fill=arguments_of("hil.experiments.core_equivalence"),
    )
    exp_sub.add_parser(
        "faults",
        help="the fault matrix (every row: safe commands, checkpoints intact), or --soak",
        fill=arguments_of("hil.experiments.faults"),
    )
    exp_sub.add_parser(
        "drift-watch",
        help="the drift watch on the simulated beam: a motor gain change seen, and nothing else",
        fill=arguments_of("hil.experiments.drift_watch"),
    )
    exp_sub.add_parser(
        "ppo-beam",
        help="stable-baselines3 PPO on the simulated beam (optional 'ppo' extra), for comparison",
        fill=arguments_of("hil.experiments.ppo_beam"),
    )
    exp_sub.add_parser(
        "peg-learning",
        help="seed 000 Fig. 7: the SRV network on the pybullet peg-in-hole, beside baselines",
        fill=arguments_of("hil.experiments.peg_learning"),
    )
    exp_sub.add_parser(
        "snake-headlift",
        help="seed 002: CACLA with an RBF network lifts the PIKo's head",
        fill=arguments_of("hil.experiments.snake_headlift"),
    )
    ex = exp_sub.add_parser(
        "excite",
        help="drive a rig with an identification signal through its safety supervisor, recording every tick",
        description="A run of CONFIG (real, emulated or simulated rig) whose commands come from a PRBS, "
        "chirp or step signal instead of the learner (which neither acts nor learns); the task's "
        "recovery, limits, bumpers, slew limit and e-stop stay. --record keeps every tick for hil identify.",
    )
    add_run_arguments(ex)
    ex.add_argument(
        "--signal", choices=("prbs", "chirp", "steps", "ramps"), default="prbs", help="default prbs"
    )
    ex.add_argument(
        "--amplitude", type=positive_float, default=3.0, metavar="V", help="peak voltage (default 3 V)"
    )
    ex.add_argument(
        "--offset",
        type=float,
        default=0.0,
        metavar="V",
        help="added to the signal: it spans offset +- amplitude (default 0 V; the gripper's "
        "-1.5..4.5 V is --offset 1.5 --amplitude 3)",
    )
    ex.add_argument(
        "--hold",
        type=positive_float,
        default=0.2,
        metavar="S",
        help="prbs: shortest time between switches; steps: shortest step; ramps: a quarter of the "
        "shortest cycle (default 0.2 s)",
    )
    ex.add_argument("--f0", type=positive_float, default=0.1, metavar="HZ", help="chirp start (0.1 Hz)")
    ex.add_argument("--f1", type=positive_float, default=3.0, metavar="HZ", help="chirp end (3 Hz)")
    gs = exp_sub.add_parser(
        "gripper-sensor-failure",
        help="seed 001 Figs. 9-12: the force-sensor failure",
        fill=arguments_of("hil.experiments.executor"),
    )
    gs.add_argument("--seed", type=int, default=0, help="seed of the teacher, the tests and the learners")
    gs.add_argument(
        "--seeds", metavar="A-B", help="several seeds (10-19, 1,4,7, or one: 3): per seed and medians"
    )
    gs.add_argument(
        "--jobs", type=positive_int, default=1, help="parallel seeds of the default executor (default 1)"
    )

    gs.add_argument(
        "--offsets", metavar="MN,...", help="also sweep the supervised rules' drops over these force offsets"
    )
    gs.add_argument("--tests", type=positive_int, default=10, help="tests per learner (default 10)")
    gs.add_argument("--interactions", type=positive_int, default=8, help="interactions per test (default 8)")
    gs.add_argument("--interaction-s", type=positive_float, default=6.0, help="length of one interaction, s")
    gs.add_argument("--config", type=Path, default=Path("deploy/gripper-sim.toml"), help="rig config")
    gs.add_argument(
        "--teacher",
        choices=("band", "minimum-force"),
        default="band",
        help="the scripted teacher: a fixed hold band, or the operator who seeks the minimum force",
    )
    gs.add_argument(
        "--teacher-trials", type=positive_int, default=15, help="good teacher trials to keep (default 15)"
    )
    gs.add_argument(
        "--max-epochs", type=positive_int, default=60, help="back-propagation epochs at most (default 60)"
    )
    gs.add_argument("--summary", type=Path, required=True, metavar="PATH", help="summary JSON")
    gs.add_argument("--plots", type=Path, metavar="DIR", help="write fig9..fig12 PNGs here")
    gs.add_argument("--quiet", action="store_true")
    return parser


def _version() -> str:
    """The installed distribution's version (``unknown`` when run from a tree that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hil")
    except PackageNotFoundError:
        return "unknown"
