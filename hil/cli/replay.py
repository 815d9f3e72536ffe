"""``hil replay``: play a recording through a rig's loop, and compare two replays or recordings.

    hil replay run CONFIG --out OUT.mcap [--recording FILE.mcap] [--rig ID] [--seed N]
                   [--checkpoint FILE] [--ticks N] [--summary PATH] [--quiet]
    hil replay diff A.mcap B.mcap [--tol 1e-9] [--rig ID] [--rig-b ID]

``run`` takes a config whose ``[backend]`` is ``kind = "replay"`` (:mod:`hil.config.replay`), or a
rig's own config and ``--recording`` (its backend is then replaced by the replay's): it plays the
recorded readings in lockstep through the config's filter, task, learner and safety supervisor, open
loop (:mod:`sim_backends.replay`), and writes its own ticks to ``OUT.mcap`` in the
form ``hil record`` writes (:mod:`hil.telemetry.session_mcap`). The learner starts fresh, seeded by
``--seed`` as ``hil run --seed`` seeds it, or from ``--checkpoint`` (a checkpoint file: the one the
recorded run resumed from reproduces its commands). No checkpoints are written.

``diff`` reads the ticks of one rig in each file, in order, and compares them tick by tick: the
time, the sensor fields, the state estimate (``filtered``), the learner's request (``action``), the
command and reward within ``--tol``, and the safety trips, the mode and the failure flag exactly.
It prints the first differing tick and, per field, the largest absolute difference and the number
of ticks that differ.

Exit codes: 0 replayed, or equal within the tolerance; 1 a runtime error, or (diff) a difference;
2 bad usage, config, checkpoint or recording (missing, not MCAP, no ticks of the rig, another rig
kind), one line.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import zip_longest
from pathlib import Path
from typing import Any, TextIO

from hil.cli.common import EXIT_CONFIG, EXIT_ERROR, EXIT_OK, positive_int

DEFAULT_TOL = 1e-9
NUMERIC_FIELDS = ("t", "action", "command", "reward")
"""Tick fields compared within the tolerance (besides the sensor fields and ``filtered``)."""
EXACT_FIELDS = ("safety", "mode", "failure")
"""Tick fields compared exactly: the safety supervisor's and the task's decisions."""
SHOW_CHARS = 80  # of a differing value in the first-difference line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``hil replay run`` and ``hil replay diff``."""
    sub = parser.add_subparsers(dest="replay", required=True)
    run = sub.add_parser("run", help="play a recording through the config's filter, task, learner, safety")
    run.add_argument("config", type=Path, help='a rig config with [backend] kind = "replay"')
    run.add_argument("--out", type=Path, required=True, metavar="OUT.mcap", help="the replay's ticks")
    run.add_argument("--recording", type=Path, metavar="FILE.mcap", help="instead of [backend] recording")
    run.add_argument("--rig", metavar="ID", help="instead of [backend] rig: whose ticks to play")
    run.add_argument("--seed", type=int, default=0, help="the learner's seed, as hil run --seed (default 0)")
    run.add_argument("--checkpoint", type=Path, metavar="FILE", help="start learner and filter from it")
    run.add_argument("--ticks", type=positive_int, metavar="N", help="stop after N ticks")
    run.add_argument("--summary", type=Path, metavar="PATH", help="write the run summary JSON here")
    run.add_argument("--quiet", action="store_true", help="no progress line")
    diff = sub.add_parser("diff", help="compare two replays or recordings tick by tick")
    diff.add_argument("a", type=Path, metavar="A.mcap")
    diff.add_argument("b", type=Path, metavar="B.mcap")
    diff.add_argument(
        "--tol",
        type=_tolerance,
        default=DEFAULT_TOL,
        help=f"numbers this close are equal (default {DEFAULT_TOL:g})",
    )
    diff.add_argument("--rig", metavar="ID", help="the rig compared (default: each file's only rig)")
    diff.add_argument("--rig-b", metavar="ID", help="the rig of B, when it differs from --rig")


def _tolerance(text: str) -> float:
    value = float(text)
    if not value >= 0 or math.isinf(value):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def run(args: argparse.Namespace) -> int:
    """``hil replay run`` or ``hil replay diff``."""
    if args.replay == "run":
        return cmd_replay_run(args)
    return cmd_replay_diff(args)


# -- hil replay run --------------------------------------------------------------------------------
def cmd_replay_run(args: argparse.Namespace) -> int:
    import dataclasses
    import signal
    from types import FrameType

    from hil.common.errors import CheckpointError, ConfigError
    from hil.common.files import write_json_atomic
    from hil.config import ReplayBackendConfig, load_config
    from hil.core.clock import VirtualClock
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session
    from hil.telemetry.session_mcap import SessionFile
    from sim_backends.replay import ReplayBackend

    config = load_config(args.config)
    backend = config.backend
    if not isinstance(backend, ReplayBackendConfig):
        if args.recording is None:
            raise ConfigError(
                args.config,
                "backend.kind",
                f'is {backend.kind!r}: hil replay run needs [backend] kind = "replay", or --recording '
                "to replay a recording through this config's filter, task, learner and safety",
            )
        # A rig's own config: its filter, task, learner and safety; the recording for its backend.
        config = dataclasses.replace(
            config, backend=ReplayBackendConfig(recording=str(args.recording), rig=args.rig)
        )
    elif args.recording is not None or args.rig is not None:
        backend = dataclasses.replace(
            backend,
            recording=str(args.recording) if args.recording is not None else backend.recording,
            rig=args.rig if args.rig is not None else backend.rig,
        )
        config = dataclasses.replace(config, backend=backend)
    clock = VirtualClock()
    try:
        rig = build_rig(config, clock=clock, seed=args.seed, lockstep=True)
    except ValueError as exc:  # a rule base or dataset named by the config is missing or wrong
        raise ConfigError(args.config, "learner", str(exc)) from exc
    replay = rig.backend
    assert isinstance(replay, ReplayBackend)  # the registry's "replay" builds one
    recording = replay.recording
    if args.checkpoint is not None:
        try:
            load_checkpoint(rig, args.checkpoint)
        except (CheckpointError, ValueError) as exc:
            rig.learner.close()
            print(f"hil: --checkpoint: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    elif recording.resumed_from is not None:
        print(
            f"hil replay: note: the recorded run resumed from {recording.resumed_from}; its learner's "
            "commands are reproduced from that checkpoint (--checkpoint)",
            file=sys.stderr,
        )
    period = recording.second_t - recording.first_t
    if math.isfinite(period) and abs(period - config.rig.period_s) > 0.01 * config.rig.period_s:
        print(
            f"hil replay: warning: the recording's ticks are {period * 1e3:.3f} ms apart, the config's "
            f"rig.period_s is {config.rig.period_s * 1e3:g} ms: the filter's model assumes the config's",
            file=sys.stderr,
        )
    options = RunOptions(
        seed=args.seed,
        lockstep=True,
        max_ticks=args.ticks,
        resume=False,
        checkpoints=False,
        progress=None if args.quiet else sys.stderr,
        announce=sys.stderr,
    )
    try:
        out = SessionFile(args.out, config.rig.id)
    except OSError as exc:
        rig.learner.close()
        print(f"hil: error: {args.out}: cannot write: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_ERROR
    session = Session(rig, clock, options, checkpoint_dir=None, telemetry=out)
    out.status_provider = session.telemetry_status

    def on_signal(signum: int, frame: FrameType | None) -> None:
        session.stop()  # after the tick in progress: the output is finished, not left a .part

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        summary = session.run()
    except BaseException:
        out.abort()
        raise
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    metadata = {
        "replay_of": str(replay.path),
        "rig": recording.rig,
        "seed": str(args.seed),
        "checkpoint": str(args.checkpoint) if args.checkpoint is not None else "",
    }
    try:
        out.close(metadata)
    except OSError as exc:
        print(f"hil: error: {args.out}: not written: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_ERROR
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    played = summary["backend_stats"]
    print(
        f"hil replay: {summary['rig']}: {played['ticks_played']} of {played['ticks_recorded']} ticks of "
        f"{replay.path} (rig {recording.rig}) replayed into {args.out} ({summary['stop_reason']}); "
        f"commands differing from the recorded: {played['commands_differing']} "
        f"(max {played['max_command_difference_V']:.3g} V)",
        file=sys.stderr,
    )
    return EXIT_OK if summary["fault"] is None else EXIT_ERROR


def load_checkpoint(rig: Any, path: Path) -> None:
    """Load the learner and filter state of the checkpoint file ``path`` into ``rig``.

    Raises:
        CheckpointError: the file cannot be read, or fails its checksum.
        ValueError: it does not fit the rig's learner or filter (one line).
    """
    from hil.core.checkpoint import read_checkpoint
    from learners.base import LearnerStateError

    payload = read_checkpoint(path)
    try:
        rig.learner.load_state_dict(payload["learner"])
        rig.filter.load_state_dict(payload["filter"])
    except (LearnerStateError, KeyError, ValueError, TypeError, IndexError) as exc:
        raise ValueError(
            f"{path}: does not fit this rig's learner or filter: {type(exc).__name__}: {exc}"
        ) from None


# -- hil replay diff -------------------------------------------------------------------------------
@dataclass
class FieldSummary:
    """One field over the compared ticks: the largest absolute difference (numbers; inf where one
    side is null and the other not) and the ticks on which it differed."""

    exact: bool
    max_abs: float = 0.0
    ticks: int = 0


@dataclass
class DiffResult:
    """What :func:`diff_ticks` found.

    Attributes:
        compared: tick pairs compared.
        only_a: ticks of A beyond B's last; ``only_b`` the other way.
        differing: tick pairs with at least one field out of tolerance.
        first: the first differing pair: (index, tick of A, tick of B, the fields' lines).
        fields: per field, in the order first seen.
    """

    compared: int = 0
    only_a: int = 0
    only_b: int = 0
    differing: int = 0
    first: tuple[int, dict[str, Any], dict[str, Any], list[str]] | None = None
    fields: dict[str, FieldSummary] = field(default_factory=dict)

    @property
    def equal(self) -> bool:
        return self.differing == 0 and self.only_a == 0 and self.only_b == 0


def _value(tick: dict[str, Any], name: str) -> Any:
    if name.startswith("filtered."):
        filtered = tick.get("filtered")
        return filtered.get(name[len("filtered.") :]) if isinstance(filtered, dict) else None
    return tick.get(name)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= SHOW_CHARS else text[: SHOW_CHARS - 3] + "..."


def _names(a: dict[str, Any], b: dict[str, Any]) -> Iterator[tuple[str, bool]]:
    """The fields to compare of a pair of ticks, with whether each is compared exactly."""
    from sim_backends.recording import sensor_fields

    for name in NUMERIC_FIELDS:
        yield name, False
    for name in dict.fromkeys(sensor_fields(a) + sensor_fields(b)):
        yield name, False
    keys: dict[str, None] = {}
    for tick in (a, b):
        filtered = tick.get("filtered")
        if isinstance(filtered, dict):
            keys.update(dict.fromkeys(str(k) for k in filtered))
    for key in keys:
        yield f"filtered.{key}", False
    for name in EXACT_FIELDS:
        yield name, True


def diff_ticks(a: Iterator[dict[str, Any]], b: Iterator[dict[str, Any]], tol: float) -> DiffResult:
    """Compare two tick streams pair by pair (see the module docstring); reads each stream once."""
    from sim_backends.recording import number

    result = DiffResult()
    for index, (x, y) in enumerate(zip_longest(a, b)):
        if x is None:
            result.only_b += 1
            continue
        if y is None:
            result.only_a += 1
            continue
        result.compared += 1
        lines = []
        for name, exact in _names(x, y):
            summary = result.fields.get(name)
            if summary is None:
                summary = result.fields[name] = FieldSummary(exact)
            va, vb = _value(x, name), _value(y, name)
            if exact:
                if va != vb:
                    summary.ticks += 1
                    lines.append(f"{name} {_show(va)} vs {_show(vb)}")
                continue
            na, nb = number(va), number(vb)
            if math.isnan(na) and math.isnan(nb):
                continue  # both null (or both missing): the same
            d = abs(na - nb)
            if math.isnan(d):  # one side null: no number is near a missing one
                d = math.inf
            summary.max_abs = max(summary.max_abs, d)
            if d > tol:
                summary.ticks += 1
                lines.append(f"{name} {_show(va)} vs {_show(vb)} (|diff| {d:.3g})")
        if lines:
            result.differing += 1
            if result.first is None:
                result.first = (index, x, y, lines)
    return result


def report(result: DiffResult, a: str, b: str, tol: float, out: TextIO) -> None:
    """Print what :func:`diff_ticks` found: the first differing tick, the per-field table, a verdict."""
    if result.first is not None:
        index, x, y, lines = result.first
        print(
            f"first difference at tick pair #{index} (A tick {x.get('tick')}, B tick {y.get('tick')}, "
            f"t {_show(x.get('t'))}): " + "; ".join(lines),
            file=out,
        )
    width = max([len("field"), *(len(name) for name in result.fields)])
    print(f"{'field':<{width}}  {'max |diff|':>10}  ticks differing", file=out)
    for name, summary in result.fields.items():
        shown = "-" if summary.exact else f"{summary.max_abs:.3g}"
        print(f"{name:<{width}}  {shown:>10}  {summary.ticks}", file=out)
    extra = []
    if result.only_a:
        extra.append(f"A has {result.only_a} ticks more")
    if result.only_b:
        extra.append(f"B has {result.only_b} ticks more")
    more = f"; {', '.join(extra)}" if extra else ""
    if result.equal:
        print(f"equal within {tol:g}: {result.compared} ticks", file=out)
    else:
        print(
            f"differ: {result.differing} of {result.compared} ticks out of tolerance {tol:g}{more}", file=out
        )


def cmd_replay_diff(args: argparse.Namespace) -> int:
    from sim_backends.recording import scan, ticks

    selected = []
    for path, rig in ((args.a, args.rig), (args.b, args.rig_b or args.rig)):
        found = scan(path)  # RecordingError (exit 2) for a missing file, not MCAP, no ticks of the rig
        info = found.select(rig)
        reader = found.reader
        if reader.truncated is not None:
            print(
                f"hil replay diff: warning: {path}: truncated or corrupt after byte {reader.read_bytes} of "
                f"{reader.size_bytes} ({reader.truncated}): comparing its {info.ticks_total} ticks before it",
                file=sys.stderr,
            )
        selected.append((path, info))
    (path_a, info_a), (path_b, info_b) = selected
    print(
        f"hil replay diff: {path_a} (rig {info_a.rig}, {info_a.ticks_total} ticks) vs {path_b} "
        f"(rig {info_b.rig}, {info_b.ticks_total} ticks), tolerance {args.tol:g}"
    )
    from sim_backends.recording import RecordingReader

    result = diff_ticks(
        ticks(RecordingReader(path_a), info_a.rig), ticks(RecordingReader(path_b), info_b.rig), args.tol
    )
    report(result, str(path_a), str(path_b), args.tol, sys.stdout)
    return EXIT_OK if result.equal else EXIT_ERROR


__all__ = ["DiffResult", "add_arguments", "cmd_replay_diff", "cmd_replay_run", "diff_ticks", "run"]
