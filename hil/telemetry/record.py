"""``hil record``: every ``hil/**`` sample on Zenoh into one MCAP file that Foxglove opens.

    hil record [--connect ENDPOINT ...] [--mode peer|client] [--scout] --out FILE.mcap
               [--duration S] [--keys 'hil/**'] [--progress S]

Without ``--connect`` (and without ``--scout``) it connects to ``tcp/127.0.0.1:7447``, where the host's
router, or ``deploy/beam-sim.toml``'s daemon (port slot 0), listens (and ``hil monitor`` looks).
When after ``SILENCE_WARN_S`` it has reached no peer or router, or has received nothing, it says so
on stderr once, with what to check.

Data flow (docs/icd.md "Telemetry over Zenoh")::

    Zenoh threads                      one writer thread
    subscriber  hil/**        ─┐
    liveliness  hil/*/alive   ─┼─> bounded queue ──> McapSink (mcap Writer) ──> FILE.mcap.part
    status replies (on alive) ─┘    (full: dropped,                                 │ finish()
                                     counted)                                        v rename
                                                                                 FILE.mcap

One MCAP channel per key (topic = the Zenoh key, message encoding ``json``), with a JSON Schema
(encoding ``jsonschema``) per message kind of docs/icd.md: telemetry, episode, event, stats, status,
alive. A telemetry channel's schema also names the sensor fields and ``filtered`` keys of its first
tick, so that Foxglove offers the plot paths ``/hil/<rig>/telemetry.ball_position_m`` and
``/hil/<rig>/telemetry.filtered.ball_velocity_m_s``. Events are recorded as Foxglove's
``foxglove.Log`` (timestamp, level, message, name = the rig id, file, line; plus hil's ``kind`` and
``detail`` as published), so Foxglove's Log panel lists them. Keys of no known kind are still
recorded, on schema-less channels (schema id 0); a payload that is not JSON goes on a second channel
of the same topic with message encoding ``application/octet-stream`` so that the JSON channels stay
decodable. A liveliness token appearing or disappearing is a message ``{"alive": true|false}`` on a
channel named by the token's key (``hil/<rig>/alive``); each appearance also queries
``hil/<rig>/status`` once and records the reply (it carries the sensors' and the estimate's units).
The schemas, the ``foxglove.Log`` form and the JSON repair are :mod:`hil.telemetry.mcap_schema`.

Times are ns: ``log_time`` is when the recorder received the sample (since the Unix epoch,
``time.time_ns()``); ``publish_time`` is the rig's time, the payload's ``t`` (the loop clock of
telemetry, event and stats messages), else the sample's Zenoh timestamp when it carries one, else
``log_time``.

SIGINT, SIGTERM and ``--duration`` stop the recording cleanly: the subscribers go, the queue drains,
the MCAP summary is written (``Writer.finish()``) and ``FILE.mcap.part`` is renamed to ``FILE.mcap``.

Exit codes: 0 recorded, 1 runtime error (Zenoh session, file), 2 usage (bad endpoint or key).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any, TextIO

from mcap.writer import Writer

from hil.telemetry.mcap_schema import (
    JSON_ENCODING,
    LIBRARY,
    PROFILE,
    RAW_ENCODING,
    SCHEMAS,
    alive_payload,
    event_as_log,
    rig_time_ns,
    schema_kind,
    strict_json,
    telemetry_schema,
)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2

DEFAULT_KEYS = "hil/**"
QUEUE_SIZE = 65536  # samples; ~1 min of 1 kHz telemetry if the disk stalls, a few MB of payloads
PROGRESS_S = 3.0
CHUNK_SIZE = 256 * 1024  # ~1 s of 1 kHz telemetry: what a SIGKILL can lose (SIGTERM loses nothing)
STATUS_QUERY_TIMEOUT_S = 2.0
WRITER_POLL_S = 0.1  # how long the writer waits for a sample before checking for the end
MAIN_POLL_S = 0.1  # how often the main thread looks at signals, the deadline and status requests
SILENCE_WARN_S = 5.0  # seconds without a peer or a message before the one-line warning
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # hil router's default, and a slot-0 daemon's (docs/fleet.md)


class McapSink:
    """Writes hil samples to one MCAP stream. Not thread-safe: one thread calls everything.

    Args:
        stream: a binary stream opened for writing; :meth:`finish` flushes it but does not close it.
        library: the writer name in the MCAP header.
        chunk_size: bytes of messages per compressed chunk; a killed recorder loses the open chunk.
    """

    def __init__(self, stream: IO[bytes], library: str = LIBRARY, chunk_size: int = CHUNK_SIZE) -> None:
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size)
        self._writer.start(profile=PROFILE, library=library)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence: Counter[int] = Counter()
        self.counts: Counter[str] = Counter()
        """Messages written, by key."""
        self.not_json: Counter[str] = Counter()
        """Messages written raw because their payload was not JSON, by key."""
        self.repaired: Counter[str] = Counter()
        """Messages whose NaN/Infinity were written as null, by key."""
        self.finished = False

    def _schema_id(self, kind: str | None, key: str, first: Any) -> int:
        if kind is None:
            return 0  # schema-less: the json message encoding allows it
        # A telemetry channel's schema names its own sensors: one per key; the others one per kind.
        which = key if kind == "telemetry" else kind
        if which not in self._schema_ids:
            schema = telemetry_schema(first) if kind == "telemetry" else SCHEMAS[kind]
            self._schema_ids[which] = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema, indent=1).encode()
            )
        return self._schema_ids[which]

    def _channel_id(self, key: str, encoding: str, first: Any) -> int:
        channel = self._channels.get((key, encoding))
        if channel is None:
            schema = self._schema_id(schema_kind(key), key, first) if encoding == JSON_ENCODING else 0
            channel = self._writer.register_channel(topic=key, message_encoding=encoding, schema_id=schema)
            self._channels[(key, encoding)] = channel
        return channel

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one sample of ``key`` received at ``log_time_ns`` (ns since the epoch).

        ``publish_time`` is the rig's time: the payload's ``t`` (s on the loop clock) in ns, else
        ``publish_time_ns`` (the sample's Zenoh timestamp), else ``log_time_ns``. An event
        (``hil/<rig>/event``) is written as a ``foxglove.Log`` (:func:`event_as_log`).

        Raises:
            RuntimeError: after :meth:`finish`.
            OSError: the stream could not be written.
        """
        if self.finished:
            raise RuntimeError("McapSink.write after finish")
        value, data, repaired = strict_json(payload)
        rig_ns = rig_time_ns(value)
        if data is None:
            encoding, data = RAW_ENCODING, payload
            self.not_json[key] += 1
        else:
            encoding = JSON_ENCODING
            if repaired:
                self.repaired[key] += 1
            if isinstance(value, dict) and schema_kind(key) == "event":
                log = event_as_log(key.split("/")[1], value, log_time_ns)
                data = json.dumps(log, separators=(",", ":")).encode()
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        channel = self._channel_id(key, encoding, value)
        self._sequence[channel] += 1
        self._writer.add_message(
            channel_id=channel,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns if rig_ns is None else rig_ns,
            sequence=self._sequence[channel] & 0xFFFFFFFF,
        )
        self.counts[key] += 1

    def write_alive(self, key: str, alive: bool, log_time_ns: int) -> None:
        """Write a liveliness change of token ``key`` (e.g. ``hil/<rig>/alive``) at ``log_time_ns``."""
        self.write(key, alive_payload(alive), log_time_ns)

    def finish(self, metadata: Mapping[str, str] | None = None) -> None:
        """Write ``metadata`` (as MCAP metadata "hil.record"), the summary and footer; flush the stream.

        Raises:
            OSError: the stream could not be written.
        """
        if self.finished:
            return
        if metadata:
            self._writer.add_metadata("hil.record", dict(metadata))
        self._writer.finish()
        self._stream.flush()
        self.finished = True


@dataclass
class RecordSummary:
    """What a recording wrote.

    Attributes:
        path: the finished MCAP file, or the ``.part`` file left behind if finishing failed.
        counts: messages written, by key.
        dropped: samples dropped because the queue was full (the writer fell behind), by key.
        not_json: messages written raw because their payload was not JSON, by key.
        elapsed_s: wall time from start to close.
        error: why the recording failed, or None.
    """

    path: Path
    counts: dict[str, int]
    dropped: dict[str, int]
    not_json: dict[str, int]
    elapsed_s: float
    error: str | None = None

    @property
    def messages(self) -> int:
        """Messages written in all."""
        return sum(self.counts.values())


# A queued sample: (key, payload, log_time_ns, publish_time_ns or None, alive change or None)
_Item = tuple[str, bytes, int, int | None, bool | None]


@dataclass
class Recorder:
    """Zenoh callbacks -> a bounded queue -> one writer thread that owns the :class:`McapSink`.

    Callbacks (:meth:`on_sample`, :meth:`on_alive`, :meth:`on_reply`) run in Zenoh's threads and only
    enqueue; a full queue drops the sample and counts it, so a stalled disk never blocks Zenoh.

    Args:
        out: the MCAP file to produce; written as ``out`` + ``.part`` and renamed by :meth:`close`.
        queue_size: samples buffered between Zenoh and the writer.
        progress: where progress lines go (None: none).
        progress_s: seconds between progress lines.
    """

    out: Path
    queue_size: int = QUEUE_SIZE
    progress: TextIO | None = None
    progress_s: float = PROGRESS_S
    metadata: dict[str, str] = field(default_factory=dict)
    status_requests: queue.SimpleQueue[str] = field(default_factory=queue.SimpleQueue)
    """Status keys (``hil/<rig>/status``) to query, filled when a rig's token appears."""

    def __post_init__(self) -> None:
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=self.queue_size)
        self._dropped: Counter[str] = Counter()
        self._drop_lock = threading.Lock()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        self.received = threading.Event()  # set by the first sample or token offered
        self._sink: McapSink | None = None
        self._started = 0.0
        self.error: BaseException | None = None

    @property
    def part(self) -> Path:
        """The file being written."""
        return self.out.with_name(self.out.name + ".part")

    @property
    def failed(self) -> bool:
        """True once the writer thread has stopped on an error."""
        return self.error is not None

    def start(self) -> None:
        """Create the ``.part`` file and start the writer thread.

        Raises:
            OSError: the file could not be created.
        """
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.part, "wb")  # noqa: SIM115 -- closed by close()
        self._sink = McapSink(self._file)
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._write_loop, name="hil-record-writer", daemon=True)
        self._thread.start()

    def offer(self, item: _Item) -> bool:
        """Queue one sample for the writer; False (and counted as dropped) if the queue is full."""
        if self._closing.is_set():
            return False
        if not self.received.is_set():
            self.received.set()
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._drop_lock:  # callbacks run on several Zenoh threads
                self._dropped[item[0]] += 1
            return False
        return True

    def on_sample(self, sample: Any) -> None:
        """Zenoh subscriber callback: queue a PUT sample (DELETEs carry no data and are skipped)."""
        log_time = time.time_ns()
        if sample.kind != _zenoh().SampleKind.PUT:
            return
        self.offer((str(sample.key_expr), sample.payload.to_bytes(), log_time, _timestamp_ns(sample), None))

    def on_alive(self, sample: Any) -> None:
        """Zenoh liveliness subscriber callback: a token appeared (PUT) or went (DELETE)."""
        log_time = time.time_ns()
        key = str(sample.key_expr)
        alive = sample.kind == _zenoh().SampleKind.PUT
        self.offer((key, b"", log_time, None, alive))
        parts = key.split("/")
        if alive and len(parts) == 3 and parts[0] == "hil" and parts[2] == "alive":
            # a new daemon (or the recorder just started): its status says which config it runs
            self.status_requests.put(f"hil/{parts[1]}/status")

    def on_reply(self, reply: Any) -> None:
        """Zenoh query callback: queue a successful status reply (errors are not data)."""
        log_time = time.time_ns()
        sample = reply.ok
        if sample is not None:
            self.offer(
                (str(sample.key_expr), sample.payload.to_bytes(), log_time, _timestamp_ns(sample), None)
            )

    def _write_loop(self) -> None:
        assert self._sink is not None
        sink = self._sink
        next_progress = time.monotonic() + self.progress_s
        try:
            while True:
                try:
                    key, payload, log_time, publish_time, alive = self._queue.get(timeout=WRITER_POLL_S)
                except queue.Empty:
                    if self._closing.is_set():
                        break  # producers are gone and everything they queued is written
                else:
                    if alive is None:
                        sink.write(key, payload, log_time, publish_time)
                    else:
                        sink.write_alive(key, alive, log_time)
                if self.progress is not None and time.monotonic() >= next_progress:
                    next_progress = time.monotonic() + self.progress_s
                    self._print_progress()
            with self._drop_lock:
                dropped = sum(self._dropped.values())
            sink.finish(
                {**self.metadata, "dropped": str(dropped), "messages": str(sum(sink.counts.values()))}
            )
            assert self._file is not None
            os.fsync(self._file.fileno())
        except BaseException as exc:  # reported by close(); the main thread stops on it
            self.error = exc

    def _print_progress(self) -> None:
        assert self._sink is not None and self.progress is not None
        counts = dict(self._sink.counts)
        with self._drop_lock:
            dropped = sum(self._dropped.values())
        per_key = ", ".join(f"{k} {n}" for k, n in sorted(counts.items()))
        print(
            f"hil record: {time.monotonic() - self._started:.1f} s, {sum(counts.values())} messages"
            f" ({per_key or 'none yet'}), {dropped} dropped",
            file=self.progress,
            flush=True,
        )

    def close(self) -> RecordSummary:
        """Stop accepting samples, write what is queued, finish the MCAP and rename it into place.

        Call after the Zenoh subscribers are gone. On a write error the ``.part`` file is left and
        the summary's ``error`` says why.
        """
        self._closing.set()
        if self._thread is not None:
            self._thread.join()
        path = self.part
        error = self.error
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                error = error or exc
        if error is None and self._file is not None:
            try:
                os.replace(self.part, self.out)
                path = self.out
            except OSError as exc:
                error = exc
        sink = self._sink
        with self._drop_lock:
            dropped = dict(self._dropped)
        return RecordSummary(
            path=path,
            counts=dict(sink.counts) if sink else {},
            dropped=dropped,
            not_json=dict(sink.not_json) if sink else {},
            elapsed_s=time.monotonic() - self._started if self._started else 0.0,
            error=None if error is None else f"{type(error).__name__}: {error}",
        )


def _zenoh() -> Any:
    import zenoh

    return zenoh


def _zenoh_message(exc: BaseException) -> str:
    """A Zenoh error's message without the Rust source location it ends with."""
    return str(exc).split(" at /", 1)[0]


def _timestamp_ns(sample: Any) -> int | None:
    """The sample's Zenoh (HLC) timestamp as ns since the Unix epoch, or None without one."""
    stamp = sample.timestamp
    if stamp is None:
        return None
    return int(stamp.get_time_as_ntp64().as_nanos())


def session_config(connect: Sequence[str], mode: str = "peer", scout: bool = False) -> Any:
    """A tool's ``zenoh.Config`` (see :func:`hil.telemetry.zenoh_tools.tool_session_config`).

    Raises:
        ValueError: ``mode`` is not peer or client, or an endpoint is malformed.
    """
    from hil.telemetry.zenoh_tools import tool_session_config

    return tool_session_config(connect, mode, scout)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``hil record`` options to ``parser``."""
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT} unless --scout)",
    )
    parser.add_argument(
        "--mode", choices=("peer", "client"), default="peer", help="client when ENDPOINT is a router"
    )
    parser.add_argument("--scout", action="store_true", help="also find peers by multicast scouting")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the MCAP file to write")
    parser.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    parser.add_argument(
        "--keys",
        default=DEFAULT_KEYS,
        metavar="KEYEXPR",
        help=f"key expression of the samples and liveliness tokens to record (default {DEFAULT_KEYS!r})",
    )
    parser.add_argument(
        "--progress",
        type=float,
        default=PROGRESS_S,
        metavar="S",
        help=f"seconds between progress lines on stderr (default {PROGRESS_S:g}; 0: none)",
    )


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT/SIGTERM or ``args.duration``; return the exit code (see module docstring)."""
    zenoh = _zenoh()
    connect = list(args.connect) or ([] if args.scout else [DEFAULT_CONNECT])
    try:
        config = session_config(connect, args.mode, args.scout)
        zenoh.KeyExpr(args.keys)
    except (ValueError, zenoh.ZError) as exc:
        print(f"hil record: {_zenoh_message(exc)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        print(
            f"hil record: cannot open a Zenoh session ({args.mode}, {connect}): {_zenoh_message(exc)}",
            file=sys.stderr,
        )
        return EXIT_ERROR
    recorder = Recorder(
        args.out,
        progress=sys.stderr if args.progress > 0 else None,
        progress_s=args.progress if args.progress > 0 else PROGRESS_S,
        metadata={"keys": args.keys, "connect": " ".join(connect), "mode": args.mode},
    )
    stop = threading.Event()
    restore = _on_signals(lambda: stop.set())
    subscribers: list[Any] = []
    try:
        try:
            recorder.start()
        except OSError as exc:
            print(f"hil record: cannot write {recorder.part}: {exc}", file=sys.stderr)
            return EXIT_ERROR
        print(f"hil record: recording {args.keys!r} to {args.out}", file=sys.stderr, flush=True)
        subscribers.append(
            session.liveliness().declare_subscriber(args.keys, recorder.on_alive, history=True)
        )
        subscribers.append(session.declare_subscriber(args.keys, recorder.on_sample))
        deadline = None if args.duration is None else time.monotonic() + args.duration
        warn_at: float | None = time.monotonic() + SILENCE_WARN_S
        while not stop.is_set() and not recorder.failed:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if warn_at is not None and now >= warn_at:
                warn_at = None
                problem = silence_problem(
                    len(session.info.routers_zid()) + len(session.info.peers_zid()),
                    recorder.received.is_set(),
                    connect,
                    args.keys,
                )
                if problem is not None:
                    print(f"hil record: warning: {problem}", file=sys.stderr, flush=True)
            wait = MAIN_POLL_S if deadline is None else min(MAIN_POLL_S, deadline - now)
            try:
                status_key = recorder.status_requests.get(timeout=wait)
            except queue.Empty:
                continue
            # queried here, not in the liveliness callback, so that no Zenoh call runs in Zenoh's threads
            session.get(status_key, recorder.on_reply, timeout=STATUS_QUERY_TIMEOUT_S)
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
        session.close()
        summary = recorder.close()
        restore()
    return _report(summary)


def silence_problem(reached: int, received: bool, connect: Sequence[str], keys: str) -> str | None:
    """What ``hil record`` says when, ``SILENCE_WARN_S`` after it started, it has ``reached`` no
    peer or router, or has ``received`` nothing; None when neither is the case.
    """
    where = ", ".join(connect) or "no --connect endpoint (scouting only)"
    if reached == 0:
        return (
            f"no Zenoh peer or router reached at {where} in {SILENCE_WARN_S:g} s: check the endpoint "
            "(--connect: a daemon's [telemetry] listen, or its router's) and that the daemon or the "
            "router (hil router, zenohd) runs there"
        )
    if not received:
        return (
            f"connected ({reached} peers or routers at {where}) but nothing received on {keys!r} in "
            f"{SILENCE_WARN_S:g} s: check that a daemon publishes there (hil run with telemetry on, "
            "not --lockstep), that the router connects it, and --keys"
        )
    return None


def _report(summary: RecordSummary) -> int:
    dropped = sum(summary.dropped.values())
    not_json = sum(summary.not_json.values())
    extra = f", {not_json} not JSON (written raw)" if not_json else ""
    line = (
        f"{summary.messages} messages on {len(summary.counts)} keys in {summary.elapsed_s:.1f} s, "
        f"{dropped} dropped (queue full){extra}"
    )
    if summary.error is not None:
        print(
            f"hil record: error: {summary.error}; partial recording left in {summary.path} ({line})",
            file=sys.stderr,
        )
        return EXIT_ERROR
    print(f"hil record: wrote {summary.path}: {line}", file=sys.stderr)
    return EXIT_OK


def _on_signals(handler: Callable[[], None]) -> Callable[[], None]:
    """Route SIGINT and SIGTERM to ``handler``; returns the function restoring the previous handlers.

    Outside the main thread (signals cannot be handled there) nothing is installed.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def on_signal(signum: int, frame: FrameType | None) -> None:
        handler()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def restore() -> None:
        for s, old in previous.items():
            signal.signal(s, old)

    return restore


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.telemetry.record``: the same as ``hil record``."""
    parser = argparse.ArgumentParser(prog="hil record", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
