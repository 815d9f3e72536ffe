"""``hil run``: one rig from its config, in real time or in lockstep, until a stop condition."""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from hil.cli.common import EXIT_CONFIG, EXIT_ERROR, EXIT_OK
from hil.common.errors import ConfigError, HilError
from hil.common.files import write_json_atomic


def cmd_run(args: argparse.Namespace, command_source: Callable[[float], float] | None = None) -> int:
    from hil.config import load_config, ports
    from hil.core.clock import VirtualClock
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session
    from hil.service.realtime import SlackCollector, SpinClock, apply_realtime

    config = load_config(args.config)
    from hil.core import numerics

    if getattr(args, "core", None) is not None:  # excite shares these arguments
        numerics.use(args.core)
    if numerics.note() is not None:
        print(f"hil: note: {numerics.note()}", file=sys.stderr)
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
        read_token(args.token_file)
        if args.token_file is not None
        else token_from_config(config.telemetry, config.rig.id)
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
    init_from = args.init_from
    if init_from is not None:
        resume = False  # the transferred state replaces this rig's own (which is archived, not lost)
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
        # An excitation run teaches the learner nothing: its checkpoints are left as they are.
        checkpoints=command_source is None,
    )
    from hil.core.control import LiveFeed
    from hil.service.sdnotify import SystemdNotifier

    telemetry = None
    if config.telemetry.enabled and not args.no_telemetry and (args.telemetry or not args.lockstep):
        from hil.telemetry.publisher import Telemetry
        from hil.telemetry.zenoh_tools import listen_problem

        listen = ports.zenoh_listen(config)
        if config.telemetry.mode == "peer":
            for endpoint in listen:
                problem = listen_problem(endpoint)
                if problem is not None:  # fail closed: the remote e-stop path would not be there
                    rig.learner.close()
                    print(
                        f"hil: {args.config}: telemetry.listen: {problem} "
                        f"({ports.origin(config, 'telemetry.listen')}); free it, give this rig a slot of "
                        "its own ([rig] port_slot = N) or an endpoint "
                        '([telemetry] listen = ["tcp/127.0.0.1:PORT"]), connect it to the host\'s router '
                        '([telemetry] mode = "client") or set [telemetry] enabled = false',
                        file=sys.stderr,
                    )
                    return EXIT_CONFIG
        resolved = dataclasses.replace(config.telemetry, listen=listen)
        telemetry = Telemetry(resolved, config.rig.id, token=token)
    # The live feed serves the dashboard, which lockstep runs never start: no per-tick copy there.
    feed = None if args.lockstep else LiveFeed(sensor_names=tuple(c.name for c in rig.backend.spec.sensors))
    notifier = SystemdNotifier()
    recorder = None
    record_error: str | None = None
    sink: Any = telemetry
    if args.record is not None:
        from hil.telemetry.run_recorder import RunRecorder, TeeSink

        recorder = RunRecorder(args.record, config.rig.id, lockstep=args.lockstep)
        sink = recorder if telemetry is None else TeeSink(telemetry, recorder)
    session = Session(
        rig,
        clock,
        options,
        checkpoint_dir=checkpoint_dir,
        telemetry=sink,
        feed=feed,
        notifier=notifier,
        command_source=command_source,
    )
    if init_from is not None:
        try:
            session.transfer_from(init_from)
        except HilError:
            rig.learner.close()
            if recorder is not None:
                recorder.close()
            raise
        # Only once the state is known to load: this rig's own checkpoints go (archived, not lost).
        archived = archive_checkpoints(checkpoint_dir)
        if archived is not None:
            print(f"hil: --init-from: previous checkpoints moved to {archived}", file=sys.stderr)
    if recorder is not None:
        recorder.status_provider = session.telemetry_status
        recorder.start()
    if telemetry is not None:
        telemetry.stats_provider = session.telemetry_stats
        telemetry.status_provider = session.telemetry_status
        telemetry.start()
    api = None
    if config.api.enabled and not args.no_api and not args.lockstep:
        from hil.service.api import ApiServer

        port = ports.api_port(config)
        api = ApiServer(session, token, config.api.host, port)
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
                f"{port} ({ports.origin(config, 'api.port')}): {reason}; free the port, give this rig "
                "a slot of its own ([rig] port_slot = N) or a port ([api] port = N, or 0 for any free "
                "one) or set [api] enabled = false",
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
        if recorder is not None:
            try:
                recorder.close()
            except HilError as exc:  # a full disk: said after the summary, and in the exit code
                record_error = str(exc)
    if realtime is not None and spin is not None:  # (both or neither)
        summary["realtime"] = {
            **realtime.to_dict(),
            "spin_us": round(spin.spin_s * 1e6, 3),
            "gc": collector.stats() if collector is not None else None,
            # Pages read back from disk during the run (evicted code or data): each one is a stall
            # of milliseconds; mlockall keeps them resident.
            "major_page_faults": resource.getrusage(resource.RUSAGE_SELF).ru_majflt - faults_before,
        }
    if recorder is not None:
        summary["record"] = recorder.stats()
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
    if record_error is not None:
        print(f"hil: error: {record_error}", file=sys.stderr)
    ok = summary["fault"] is None and not summary_failed and record_error is None
    return EXIT_OK if ok else EXIT_ERROR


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
