"""``hil emulate``: a simulated rig in real time behind its real wire (see :mod:`sim_backends.emulator`)."""

from __future__ import annotations

import argparse
import signal
import sys
from types import FrameType

from hil.cli.common import EXIT_CONFIG, EXIT_OK
from hil.common.files import write_json_atomic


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
