"""``hil router``: a Zenoh router in this process, for sites without ``zenohd``.

    hil router [--listen ENDPOINT ...] [--config FILE.json5] [--scout]

The rig daemons, ``hil monitor`` and the dashboard connect to it as clients (``--mode client --connect
tcp/HOST:7447``). It runs until SIGTERM or SIGINT and prints one line, ``hil router: listening on ...``,
once its listeners are bound, so a supervisor or a test can wait for that line.

Choices, and why:

- The default listen endpoint is ``tcp/127.0.0.1:7447`` (loopback). Exposing the router to a network is a
  decision the user makes explicitly with ``--listen tcp/0.0.0.0:7447`` or with ``deploy/zenoh-router.json5``.
- Multicast scouting is off unless ``--scout`` is given or the config file turns it on explicitly: zenoh's
  own default for a router is on, and a rig's telemetry should not be discovered by whatever else is on the
  LAN by accident.
- ``--listen`` replaces the config file's listen endpoints (so the production file can be reused on a test
  port); everything else in the file is used as written.

Exit codes: 0 stopped by a signal, 1 the router could not start (e.g. the port is in use), 2 bad usage or
config (unreadable file, bad endpoint, a file whose ``mode`` is not ``router``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class RouterConfigError(ValueError):
    """The router's configuration is unusable (bad file, endpoint or mode); maps to exit code 2."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``hil router``'s options to ``parser``."""
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_LISTEN}; "
        "tcp/0.0.0.0:7447 exposes the router to the network); replaces the config file's endpoints",
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE.json5",
        help="a zenoh config file, e.g. deploy/zenoh-router.json5 (the same file zenohd -c takes)",
    )
    parser.add_argument(
        "--scout",
        action="store_true",
        help="enable multicast scouting (off unless the config file enables it)",
    )


def build_config(
    listen: list[str] | None = None, config_file: Path | None = None, scout: bool = False
) -> zenoh.Config:
    """The router's zenoh.Config: ``config_file`` (if any) with our defaults and overrides applied.

    Args:
        listen: endpoints replacing the file's ``listen/endpoints``; ``None`` keeps the file's, or uses
            :data:`DEFAULT_LISTEN` if the file has none.
        config_file: a JSON5 zenoh config; its ``mode``, if set, must be ``"router"``.
        scout: force multicast scouting on; otherwise it is off unless the file sets it.

    Raises:
        RouterConfigError: the file cannot be read or parsed, an endpoint is malformed, or the file's mode
            is not ``router``.
    """
    try:
        if config_file is not None:
            if not config_file.is_file():
                raise RouterConfigError(f"{config_file}: no such file")
            conf = zenoh.Config.from_file(str(config_file))
        else:
            conf = zenoh.Config()
    except zenoh.ZError as e:
        raise RouterConfigError(f"{config_file}: {e}") from e
    where = f"{config_file}: " if config_file is not None else ""
    mode = _get(conf, "mode")
    if mode not in (None, "router"):
        raise RouterConfigError(f'{where}mode: expected "router", got {mode!r}')
    try:
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        elif _get(conf, "listen/endpoints") in ([], _get(zenoh.Config(), "listen/endpoints")):
            # The file set no endpoints, so zenoh's own default applies: tcp/[::]:7447 for a router, i.e.
            # every interface. Exposing the router is the user's explicit choice, so loopback instead.
            # (zenoh reports an unset value as that default, hence the comparison.)
            conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
        if scout:
            conf.insert_json5("scouting/multicast/enabled", "true")
        elif _get(conf, "scouting/multicast/enabled") is None:
            conf.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as e:
        raise RouterConfigError(f"{where}listen/endpoints: {e}") from e
    return conf


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The router's configured listen endpoints, flattened (zenoh also allows a per-mode mapping)."""
    value = _get(conf, "listen/endpoints")
    if isinstance(value, dict):
        value = value.get("router", [])
    if isinstance(value, str):
        return [value]
    return [str(v) for v in value or []]


def run(args: argparse.Namespace) -> int:
    """Run the router until SIGTERM or SIGINT; returns the exit code (0 stopped, 1 failed, 2 usage).

    Must be called from the main thread (it installs signal handlers, restoring the previous ones on exit).
    """
    try:
        conf = build_config(args.listen, args.config, args.scout)
    except RouterConfigError as e:
        print(f"hil router: {e}", file=sys.stderr)
        return EXIT_USAGE
    endpoints = listen_endpoints(conf)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    # Handlers go in before the session opens so a SIGTERM arriving during start-up still stops us cleanly.
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            print(f"hil router: cannot start: {e}", file=sys.stderr)
            return EXIT_ERROR
        try:
            print(f"hil router: listening on {', '.join(endpoints)} (zid {session.info.zid()})", flush=True)
            # A bounded wait, so the signal handler gets to run promptly even where a blocked lock acquire
            # would not be interrupted.
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print("hil router: stopped", file=sys.stderr, flush=True)
    return EXIT_OK


def _get(conf: zenoh.Config, key: str) -> Any:
    """The JSON value at ``key`` of ``conf`` (``None`` when unset)."""
    return json.loads(conf.get_json(key))


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.telemetry.router``: the same as ``hil router``."""
    parser = argparse.ArgumentParser(prog="hil router", description="Run a Zenoh router in this process.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
