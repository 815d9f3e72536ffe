"""``hil monitor``: a live terminal view of every rig publishing on Zenoh.

    hil monitor [--connect ENDPOINT ...] [--mode peer|client] [--scout] [--json] [--duration S] [RIG ...]

Rigs are found through their liveliness tokens ``hil/<rig>/alive`` (declared with history, so rigs that were
already running when the monitor started are seen too); the monitor subscribes to ``hil/<rig>/telemetry``,
``stats``, ``event`` and ``episode`` of every rig, or only of the RIG ids given, and shows one table row per
rig: whether its token is alive (since when) or gone (when), mode, tick rate, lateness p99, overruns, last
reward, failures and longest run; the rigs' recent events are listed under the table. The view fits an
80-column terminal.

``--json`` prints one JSON object per line instead, flushed, for scripts::

    {"key": "hil/rigA/telemetry", "rig": "rigA", "kind": "telemetry", "payload": {...}}
    {"key": "hil/rigA/alive", "rig": "rigA", "kind": "alive", "t": 1718000000.1}   (and "gone")

A payload that is not a UTF-8 JSON object is counted (per rig and in total) and, in ``--json``, printed with
``"payload": null`` and an ``"error"``; it never stops the monitor.

The state (:class:`MonitorState`) is a pure class fed with ``(key, payload)`` pairs and liveliness changes
that renders to a :class:`rich.table.Table`; :func:`run` is only the Zenoh and terminal plumbing around it.

Exit codes: 0 done (``--duration`` elapsed, Ctrl-C or SIGTERM), 1 the session could not be opened (e.g. no
router at the ``--connect`` endpoint in client mode), 2 bad usage (bad endpoint or rig id).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import zenoh
from rich import box
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from hil.telemetry.zenoh_tools import tool_session_config

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2

#: The data keys the monitor subscribes to, per rig: ``hil/<rig>/<kind>``.
KINDS = ("telemetry", "stats", "event", "episode")
#: Where a bare ``hil monitor`` looks: ``hil router``'s default listen endpoint.
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: Characters zenoh gives a meaning in key expressions; a rig id containing one would subscribe to others.
_KEY_SPECIAL = set("/*$#?")
# The tick rate computed from telemetry is averaged over about this much of the rig's loop clock (s).
_RATE_WINDOW_S = 1.0
# Telemetry lateness samples kept to estimate p99 when no stats have arrived (about 1 s at 1 kHz).
_LATENESS_SAMPLES = 1000
_REFRESH_S = 0.25
#: The width the monitor's view fits at its natural size: an 80-column terminal.
WIDTH = 80


class PayloadError(ValueError):
    """A payload is not a UTF-8 JSON object."""


def parse_key(key: str) -> tuple[str, str] | None:
    """Split ``hil/<rig>/<kind>`` into ``(rig, kind)``; ``None`` for any other key."""
    parts = key.split("/")
    if len(parts) != 3 or parts[0] != "hil" or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def decode_payload(data: bytes) -> dict[str, Any]:
    """Decode a JSON-object payload.

    Raises:
        PayloadError: ``data`` is not UTF-8, not JSON, or not a JSON object.
    """
    try:
        value = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise PayloadError(f"{type(e).__name__}: {e}") from e
    if not isinstance(value, dict):
        raise PayloadError(f"expected a JSON object, got {type(value).__name__}")
    return value


def _number(value: Any) -> float | None:
    """``value`` as a finite float; ``None`` if missing, not a number (bools excluded) or not finite."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _path(data: Any, *keys: str) -> Any:
    """``data[k0][k1]...``, or ``None`` as soon as a level is missing or not a mapping."""
    for k in keys:
        if not isinstance(data, dict):
            return None
        data = data.get(k)
    return data


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats replaced by ``None``, so the output is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def _clock_text(t: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t))


@dataclass
class RigRow:
    """What the monitor knows about one rig. Times are wall-clock seconds (``time.time()`` scale)."""

    rig: str
    alive: bool | None = None  # None: no liveliness token seen yet
    alive_since: float | None = None
    gone_at: float | None = None
    last_seen: float | None = None
    mode: str | None = None
    safety: list[str] = field(default_factory=list)
    reward: float | None = None
    tick: int | None = None
    stats: dict[str, Any] | None = None
    episodes: int = 0
    longest_episode_ticks: int | None = None
    messages: int = 0
    errors: int = 0
    events: deque[str] = field(default_factory=lambda: deque(maxlen=3))
    # Rate computed from telemetry: the anchor (loop time s, tick) of the current window, and the last rate.
    rate_anchor: tuple[float, int] | None = None
    computed_rate_hz: float | None = None
    lateness_us: deque[float] = field(default_factory=lambda: deque(maxlen=_LATENESS_SAMPLES))

    @property
    def tick_rate_hz(self) -> tuple[float | None, bool]:
        """(rate in Hz, whether it was computed from telemetry rather than reported in stats)."""
        reported = _number(_path(self.stats, "tick_rate_hz"))
        if reported is not None:
            return reported, False
        return self.computed_rate_hz, True

    @property
    def lateness_p99_us(self) -> tuple[float | None, bool]:
        """(loop lateness p99 in µs, whether it was estimated from telemetry rather than from stats)."""
        reported = _number(_path(self.stats, "loop", "lateness_us", "p99"))
        if reported is not None:
            return reported, False
        if not self.lateness_us:
            return None, True
        ordered = sorted(self.lateness_us)
        return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)], True

    @property
    def failures(self) -> int | None:
        """Failures from stats (counted since the rig started); else episodes seen since the monitor did."""
        reported = _number(_path(self.stats, "failures"))
        if reported is not None:
            return int(reported)
        return self.episodes if self.episodes else None

    @property
    def longest_run_ticks(self) -> int | None:
        """Longest run from stats; else the longest episode seen by the monitor."""
        reported = _number(_path(self.stats, "longest_run_ticks"))
        if reported is not None:
            return int(reported)
        return self.longest_episode_ticks


class MonitorState:
    """The monitor's model: rigs and what their messages said. Pure: no Zenoh, no threads, no terminal.

    Feed it with :meth:`on_sample` (a data key and its payload bytes) and :meth:`on_liveliness` (a token
    appearing or vanishing); each returns the JSON record ``--json`` prints. :meth:`render` draws the table.

    Args:
        rigs: show only these rig ids (and show them before they are seen); empty: every rig.
        events_shown: recent event and episode lines kept per rig.
        wall_clock: the time source for "alive since" / "gone at" (s, ``time.time()`` scale); injected for
            tests.
    """

    def __init__(
        self,
        rigs: Iterable[str] = (),
        *,
        events_shown: int = 3,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.only = frozenset(rigs)
        self.events_shown = events_shown
        self.wall_clock = wall_clock
        self.rows: dict[str, RigRow] = {}
        self.messages = 0
        self.decode_errors = 0
        for rig in sorted(self.only):
            self._row(rig)

    def _row(self, rig: str) -> RigRow:
        row = self.rows.get(rig)
        if row is None:
            row = self.rows[rig] = RigRow(rig, events=deque(maxlen=self.events_shown))
        return row

    def _wanted(self, rig: str) -> bool:
        return not self.only or rig in self.only

    def on_liveliness(self, key: str, alive: bool) -> dict[str, Any] | None:
        """A liveliness token ``hil/<rig>/alive`` appeared (``alive``) or vanished.

        Returns:
            ``{"key", "rig", "kind": "alive"|"gone", "t"}`` (t: wall clock, s), or ``None`` if the key is
            not a rig token or the rig is filtered out.
        """
        parsed = parse_key(key)
        if parsed is None or parsed[1] != "alive" or not self._wanted(parsed[0]):
            return None
        rig = parsed[0]
        now = self.wall_clock()
        row = self._row(rig)
        if alive and row.alive:
            pass  # the same token reported twice (history racing a live update): keep "since"
        elif alive:
            row.alive, row.alive_since, row.gone_at = True, now, None
            # A rig that comes back is a restarted daemon: its ticks start again.
            row.rate_anchor = None
        else:
            row.alive, row.gone_at = False, now
        return {"key": key, "rig": rig, "kind": "alive" if alive else "gone", "t": now}

    def on_sample(self, key: str, payload: bytes) -> dict[str, Any] | None:
        """A message on ``hil/<rig>/<kind>``.

        A payload that does not decode is counted in :attr:`decode_errors` and in the rig's row; fields of the
        wrong type are ignored (shown as "-"), never raised.

        Returns:
            ``{"key", "rig", "kind", "payload"}`` (plus ``"error"`` with ``"payload": None`` when the payload
            did not decode), or ``None`` if the key is not ``hil/<rig>/<kind>`` or the rig is filtered out.
        """
        parsed = parse_key(key)
        if parsed is None or not self._wanted(parsed[0]):
            return None
        rig, kind = parsed
        row = self._row(rig)
        now = self.wall_clock()
        row.last_seen = now
        row.messages += 1
        self.messages += 1
        try:
            data = decode_payload(payload)
        except PayloadError as e:
            row.errors += 1
            self.decode_errors += 1
            return {"key": key, "rig": rig, "kind": kind, "payload": None, "error": str(e)}
        if kind == "telemetry":
            self._telemetry(row, data)
        elif kind == "stats":
            row.stats = data
            if isinstance(data.get("mode"), str):
                row.mode = data["mode"]
        elif kind == "event":
            detail = data.get("detail")
            text = json.dumps(detail, separators=(",", ":"), default=str) if detail else ""
            if len(text) > 60:
                text = text[:57] + "..."
            row.events.append(f"{_clock_text(now)} {data.get('kind', '?')} {text}".rstrip())
        elif kind == "episode":
            self._episode(row, data, now)
        return {"key": key, "rig": rig, "kind": kind, "payload": _json_safe(data)}

    def _telemetry(self, row: RigRow, data: dict[str, Any]) -> None:
        if isinstance(data.get("mode"), str):
            row.mode = data["mode"]
        safety = data.get("safety")
        row.safety = [str(s) for s in safety] if isinstance(safety, list) else []
        reward = _number(data.get("reward"))
        if reward is not None:
            row.reward = reward
        lateness = _number(data.get("lateness_us"))
        if lateness is not None:
            row.lateness_us.append(lateness)
        t, tick = _number(data.get("t")), _number(data.get("tick"))
        if t is None or tick is None:
            return
        row.tick = int(tick)
        anchor = row.rate_anchor
        if anchor is None or t < anchor[0] or tick < anchor[1]:
            # First sample, or the rig restarted (loop clock or tick went back): start a new window.
            row.rate_anchor = (t, int(tick))
        elif t - anchor[0] >= _RATE_WINDOW_S:
            row.computed_rate_hz = (tick - anchor[1]) / (t - anchor[0])
            row.rate_anchor = (t, int(tick))
        elif row.computed_rate_hz is None and t > anchor[0]:
            # A provisional rate before the first full window, so the column fills in at once.
            row.computed_rate_hz = (tick - anchor[1]) / (t - anchor[0])

    def _episode(self, row: RigRow, data: dict[str, Any], now: float) -> None:
        row.episodes += 1
        ticks = _number(data.get("ticks"))
        if ticks is not None:
            row.longest_episode_ticks = max(row.longest_episode_ticks or 0, int(ticks))
        ret = _number(data.get("return"))
        index = data.get("index", "?")
        parts = [
            f"{int(ticks)} ticks" if ticks is not None else None,
            f"return {ret:.3g}" if ret is not None else None,
        ]
        cause = data.get("cause")
        text = ", ".join(p for p in parts if p)
        if cause:
            text += f" ({cause})"
        row.events.append(f"{_clock_text(now)} episode {index}: {text}")

    def render(self, caption: str | None = None) -> Group:
        """The view: a table with one row per rig (sorted by id), the rigs' recent events under it, the
        totals line, and ``caption`` on a line of its own.

        Everything fits :data:`WIDTH` columns at its natural width (an 80-column terminal shows it
        unwrapped): event lines longer than that are cut with "...". Values marked ``~`` are estimated
        from telemetry because no stats message has arrived yet.
        """
        table = Table(
            title="hil monitor",
            title_justify="left",
            box=box.SIMPLE_HEAD,
            show_edge=False,
            padding=(0, 0),
            expand=False,
        )
        table.add_column("rig", style="bold", max_width=16, overflow="ellipsis")
        table.add_column("status")
        table.add_column("mode", max_width=11)  # and the safety trips, one a line
        table.add_column("Hz", justify="right")
        table.add_column("late\np99 us", justify="right")
        table.add_column("over-\nruns", justify="right")
        table.add_column("reward", justify="right")
        table.add_column("fail-\nures", justify="right")
        table.add_column("longest\nrun", justify="right")
        events: list[Text] = []
        for rig in sorted(self.rows):
            row = self.rows[rig]
            overruns = _number(_path(row.stats, "loop", "overruns"))
            table.add_row(
                row.rig,
                _status_text(row),
                _mode_text(row),
                _estimated(row.tick_rate_hz, "{:.1f}"),
                _estimated(row.lateness_p99_us, "{:.0f}"),
                "-" if overruns is None else str(int(overruns)),
                "-" if row.reward is None else f"{row.reward:.3g}",
                "-" if row.failures is None else str(row.failures),
                "-" if row.longest_run_ticks is None else str(row.longest_run_ticks),
            )
            events.extend(Text(_fit(f"{row.rig}  {line}")) for line in row.events)
        totals = f"{len(self.rows)} rigs, {self.messages} messages, {self.decode_errors} undecodable"
        lines: list[Any] = [table]
        if events:
            lines.append(Text("last events", style="bold"))
            lines.extend(events)
        lines.append(Text(totals, style="red" if self.decode_errors else ""))
        if caption:
            lines.append(Text(caption))
        return Group(*lines)


def _fit(line: str, width: int = WIDTH) -> str:
    """``line`` cut to ``width`` characters, ending in "..." when it was longer."""
    return line if len(line) <= width else line[: width - 3] + "..."


def _status_text(row: RigRow) -> Text:
    text = _liveness_text(row)
    if row.errors:
        text.append(f"\n{row.errors} bad msg{'s' if row.errors != 1 else ''}", style="red")
    return text


def _liveness_text(row: RigRow) -> Text:
    if row.alive:
        since = f" {_clock_text(row.alive_since)}" if row.alive_since is not None else ""
        return Text("alive" + since, style="green")
    if row.alive is False:
        return Text(f"gone {_clock_text(row.gone_at)}" if row.gone_at is not None else "gone", style="red")
    if row.messages:
        # Data but no token: a rig whose token we missed, or a publisher that is not a hil daemon.
        return Text("no token", style="yellow")
    return Text("waiting", style="dim")


_MODE_STYLES = {"active": "green", "inactive": "dim", "fault": "red", "estop": "bold red"}


def _mode_text(row: RigRow) -> Text:
    if row.mode is None:
        return Text("-")
    text = Text(row.mode, style=_MODE_STYLES.get(row.mode, ""))
    if row.safety:
        text.append("".join("\n" + trip for trip in row.safety), style="red")
    return text


def _estimated(value: tuple[float | None, bool], fmt: str) -> str:
    number, estimated = value
    if number is None:
        return "-"
    return ("~" if estimated else "") + fmt.format(number)


# ---------------------------------------------------------------------------------------------- plumbing


class MonitorUsageError(ValueError):
    """Bad command-line values (endpoint, mode, rig id); maps to exit code 2."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``hil monitor``'s options to ``parser``."""
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT} unless --scout)",
    )
    parser.add_argument(
        "--mode",
        choices=("peer", "client"),
        default="peer",
        help="zenoh session mode: client when --connect names a router (default peer)",
    )
    parser.add_argument(
        "--scout", action="store_true", help="also find peers and routers by multicast scouting"
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON line per message instead of a table"
    )
    parser.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    parser.add_argument("rigs", nargs="*", metavar="RIG", help="rig ids to show (default: every rig)")


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def session_config(connect: Sequence[str], mode: str, scout: bool) -> zenoh.Config:
    """A tool's zenoh.Config (see :func:`hil.telemetry.zenoh_tools.tool_session_config`).

    Raises:
        MonitorUsageError: an endpoint is malformed, or ``mode`` is not peer or client.
    """
    try:
        return tool_session_config(connect, mode, scout)
    except ValueError as e:
        raise MonitorUsageError(str(e)) from e


def _check_rig_id(rig: str) -> None:
    if not rig or _KEY_SPECIAL & set(rig):
        raise MonitorUsageError(f"rig id {rig!r}: must be non-empty and contain none of / * $ # ?")


def run(args: argparse.Namespace) -> int:
    """Run the monitor until ``args.duration`` s have passed, Ctrl-C or SIGTERM; returns the exit code.

    Signal handlers are installed (and restored) only when called from the main thread; elsewhere only the
    duration ends it.
    """
    try:
        for rig in args.rigs:
            _check_rig_id(rig)
        connect = args.connect or ([] if args.scout else [DEFAULT_CONNECT])
        conf = session_config(connect, args.mode, args.scout)
    except MonitorUsageError as e:
        print(f"hil monitor: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        print(f"hil monitor: cannot open a {args.mode} session to {', '.join(connect)}: {e}", file=sys.stderr)
        return EXIT_ERROR

    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum: int, frame: FrameType | None) -> None:
            stop.set()

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _monitor(session, args, stop, connect)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _monitor(
    session: zenoh.Session, args: argparse.Namespace, stop: threading.Event, connect: list[str]
) -> int:
    state = MonitorState(args.rigs)
    # Zenoh calls back on its own threads; everything goes through one queue so the state model stays
    # single-threaded (and --json lines come out whole, in arrival order).
    inbox: queue.SimpleQueue[tuple[str, str, bytes]] = queue.SimpleQueue()

    def on_data(sample: zenoh.Sample) -> None:
        inbox.put(("data", str(sample.key_expr), sample.payload.to_bytes()))

    def on_token(sample: zenoh.Sample) -> None:
        kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
        inbox.put((kind, str(sample.key_expr), b""))

    patterns = list(args.rigs) or ["*"]
    subscribers: list[zenoh.Subscriber[None]] = []
    deadline = None if args.duration is None else time.monotonic() + args.duration
    live: Live | None = None
    try:
        # Data subscribers first: by the time the token history says a rig is alive, its messages are routed.
        for pattern in patterns:
            for kind in KINDS:
                subscribers.append(session.declare_subscriber(f"hil/{pattern}/{kind}", on_data))
        for pattern in patterns:
            subscribers.append(
                session.liveliness().declare_subscriber(f"hil/{pattern}/alive", on_token, history=True)
            )
        if not args.json:
            live = Live(state.render(), console=Console(), refresh_per_second=1 / _REFRESH_S, transient=False)
            live.start()
        next_render = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            timeout = _REFRESH_S if deadline is None else min(_REFRESH_S, deadline - now)
            try:
                kind, key, payload = inbox.get(timeout=timeout)
            except queue.Empty:
                pass
            else:
                if kind == "data":
                    record = state.on_sample(key, payload)
                else:
                    record = state.on_liveliness(key, kind == "alive")
                if args.json and record is not None:
                    sys.stdout.write(json.dumps(record, allow_nan=False, default=str) + "\n")
                    sys.stdout.flush()
            if live is not None and time.monotonic() >= next_render:
                live.update(state.render(_connection_caption(session, connect)))
                next_render = time.monotonic() + _REFRESH_S
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:
        # `hil monitor --json | head`: the reader left, which is an ordinary way to stop. Point stdout at
        # /dev/null so the interpreter's final flush does not raise again (Python's documented recipe).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    finally:
        if live is not None:
            live.update(state.render(_connection_caption(session, connect)))
            live.stop()
        for sub in subscribers:
            sub.undeclare()
        session.close()
    return EXIT_OK


def _connection_caption(session: zenoh.Session, connect: list[str]) -> str:
    routers, peers = len(session.info.routers_zid()), len(session.info.peers_zid())
    return f"{routers} routers, {peers} peers via {', '.join(connect) or 'scouting'}"


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.telemetry.monitor``: the same as ``hil monitor``."""
    parser = argparse.ArgumentParser(prog="hil monitor", description="Live view of the rigs on Zenoh.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
