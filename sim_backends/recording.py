"""hil's MCAP recordings read back: the ticks, status and events of one rig, streamed.

A recording (``hil record``, ``hil replay run --out``; docs/icd.md "In an MCAP recording") holds a
channel per Zenoh key; this module reads the JSON messages of ``hil/<rig>/telemetry``,
``hil/<rig>/status`` and ``hil/<rig>/event`` in file order, for the replay backend
(:mod:`sim_backends.replay`) and ``hil replay diff``.

A recording is untrusted input. It is streamed (one MCAP chunk in memory at a time, never the
file), every size a record claims is capped before anything is allocated for it (a record, a chunk
uncompressed, a message, the number of channels, rigs and sensors), and garbage never raises
anything but :class:`~hil.common.errors.RecordingError` with one line: a file that is missing or
not MCAP. A file that ends early (a recorder that was killed, ``FILE.mcap.part``) or goes bad in
the middle is read as far as it is readable; :attr:`RecordingReader.truncated` says where and why.
A message that is not a JSON object within the caps is skipped and counted.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import re
import struct
from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, McapRecord
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from hil.common.errors import RecordingError
from hil.common.tick_fields import channel_name_problem

MAX_RECORD_BYTES = 64 * 2**20  # an MCAP record (hil record writes chunks of 256 KiB) is at most this
MAX_CHUNK_BYTES = 64 * 2**20  # a chunk's uncompressed size is at most this (checked while inflating)
MAX_MESSAGE_BYTES = 2**20  # a tick is ~400 bytes, a status ~2 KB: larger messages are skipped
MAX_CHANNELS = 4096  # channels remembered; later ones are ignored (a recording of a fleet has ~10/rig)
MAX_RIGS = 64  # rigs whose ticks are counted by a scan
MAX_SENSORS = 256  # sensor fields of a tick
MAX_NAME_CHARS = 128  # of a sensor's name
MAX_TEXT = 512  # characters kept of a text field (a checkpoint path in an event)

KINDS = ("telemetry", "status", "event")
"""The message kinds read (the last chunk of ``hil/<rig>/<kind>``)."""

_RIG_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_RIG_KINDS = ("beam", "gripper")
# What a bad file can make the mcap reader (or an inflater) raise: all mean "unreadable from here".
_UNREADABLE: tuple[type[Exception], ...] = (
    McapError,
    struct.error,
    EOFError,
    ValueError,  # UnicodeDecodeError included
    RuntimeError,  # lz4's errors
    OverflowError,
    MemoryError,
)


@dataclass(frozen=True)
class HilMessage:
    """One JSON message of a rig: ``kind`` is ``telemetry``, ``status`` or ``event`` (as recorded:
    an event is a ``foxglove.Log`` with hil's ``kind`` and ``detail``)."""

    rig: str
    kind: str
    payload: dict[str, Any]


def _topic(topic: str) -> tuple[str, str] | None:
    """(rig, kind) of a topic ``hil/<rig>/<kind>`` of a kind of :data:`KINDS`, else None."""
    parts = topic.split("/")
    if len(parts) == 3 and parts[0] == "hil" and parts[2] in KINDS and _RIG_ID_RE.fullmatch(parts[1]):
        return parts[1], parts[2]
    return None


def _inflate(chunk: Chunk) -> bytes:
    """A chunk's records, uncompressed; never more than :data:`MAX_CHUNK_BYTES` however the
    compressed data lies about its size (zstd's frame header, lz4's ratio).

    Raises:
        ValueError: a size beyond the cap or other than the chunk says, an unknown compression.
    """
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"a chunk of {size} bytes uncompressed (more than {MAX_CHUNK_BYTES})")
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        import zstandard

        out = bytearray()
        try:
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)) as stream:
                while len(out) <= size:
                    part = stream.read(size + 1 - len(out))
                    if not part:
                        break
                    out += part
        except zstandard.ZstdError as exc:
            raise ValueError(f"a zstd chunk that does not inflate: {exc}") from None
        data = bytes(out)
    elif chunk.compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]  # lz4 ships no type hints

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    else:
        raise ValueError(f"a chunk compressed with {chunk.compression[:40]!r} (known: zstd, lz4, none)")
    if len(data) != size:
        raise ValueError(f"a chunk of {len(data)} bytes uncompressed where it says {size}")
    return data


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    records: list[McapRecord] = breakup_chunk(
        dataclasses.replace(chunk, compression="", data=_inflate(chunk)), validate_crc=True
    )
    return records


@dataclass
class RecordingReader:
    """One streaming pass over a recording's hil messages (:meth:`messages`).

    Attributes:
        path: the MCAP file.
        truncated: why reading stopped before the file's end (None: it was read to its footer).
        read_bytes: the end of the last record read whole, bytes from the start (the file's size
            when it was read to the end).
        size_bytes: the file's size, bytes.
        skipped: messages on hil channels that were not JSON objects within the caps.
    """

    path: Path
    truncated: str | None = None
    read_bytes: int = 0
    size_bytes: int = 0
    skipped: int = 0

    def messages(self) -> Generator[HilMessage, None, None]:
        """The JSON messages of :data:`KINDS` on ``hil/<rig>/<kind>`` channels, in file order.

        Raises:
            RecordingError: the file cannot be opened, or is not MCAP (one line).
        """
        try:
            f = open(self.path, "rb")  # noqa: SIM115 -- closed by the with below, also when abandoned
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        with f:
            self.size_bytes = os.fstat(f.fileno()).st_size
            records = StreamReader(f, emit_chunks=True, record_size_limit=MAX_RECORD_BYTES).records
            channels: dict[int, tuple[str, str] | None] = {}
            started = False
            while True:
                try:
                    record = next(records)
                    inner = _chunk_records(record) if isinstance(record, Chunk) else [record]
                except StopIteration:
                    break
                except _UNREADABLE as exc:
                    why = " ".join(f"{type(exc).__name__}: {exc}".split()).rstrip(":")[:200]
                    if not started:
                        raise RecordingError(f"{self.path}: not an MCAP recording ({why})") from None
                    self.truncated = why  # read_bytes: the end of the last record read whole
                    return
                started = True
                self.read_bytes = f.tell()
                for r in inner:
                    if isinstance(r, Channel):
                        known = _topic(r.topic) if r.message_encoding == "json" else None
                        if r.id in channels or len(channels) < MAX_CHANNELS:
                            channels[r.id] = known
                    elif isinstance(r, McapMessage):
                        where = channels.get(r.channel_id)
                        if where is None:
                            continue
                        payload = self._decode(r.data)
                        if payload is not None:
                            yield HilMessage(where[0], where[1], payload)
            self.read_bytes = self.size_bytes

    def _decode(self, data: bytes) -> dict[str, Any] | None:
        if len(data) > MAX_MESSAGE_BYTES:
            self.skipped += 1
            return None
        try:
            value = json.loads(data)
        except (ValueError, RecursionError):  # not UTF-8 or not JSON (UnicodeDecodeError is a ValueError)
            value = None
        if not isinstance(value, dict):
            self.skipped += 1
            return None
        return value


def goes_back(last: tuple[float, int | None] | None, when: tuple[float, int | None]) -> bool:
    """Whether a tick at ``when`` (``t``, ``tick``) after one at ``last`` starts a new run: a
    restarted daemon counts its ticks and (in lockstep) its time from 0 again."""
    if last is None:
        return False
    return when[0] < last[0] or (when[1] is not None and last[1] is not None and when[1] <= last[1])


def number(value: Any) -> float:
    """A JSON value as a float: a number as itself, null (NaN on the wire) and anything else NaN."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    try:
        return float(value)
    except OverflowError:  # an integer beyond float range: no reading
        return math.nan


def tick_time(payload: dict[str, Any]) -> tuple[float, int | None] | None:
    """(``t``, ``tick``) of a telemetry payload, or None if it is no tick (no finite ``t``);
    ``tick`` is None when it is not an integer."""
    t = number(payload.get("t"))
    if not math.isfinite(t):
        return None
    k = payload.get("tick")
    return t, k if isinstance(k, int) and not isinstance(k, bool) else None


def sensor_fields(tick: dict[str, Any]) -> list[str]:
    """The sensor fields of a tick: its fields other than the tick's own whose values are numbers
    or null and whose names could name a sensor (plain identifiers of at most
    :data:`MAX_NAME_CHARS`), in the tick's order (the order of the daemon's sensors); at most
    :data:`MAX_SENSORS`."""
    names = [
        name
        for name, value in tick.items()
        if (value is None or (isinstance(value, int | float) and not isinstance(value, bool)))
        and len(name) <= MAX_NAME_CHARS
        and channel_name_problem(name) is None
    ]
    return names[:MAX_SENSORS]


def _channels(value: Any) -> list[tuple[str, str]] | None:
    """A status ``sensors`` / ``state`` list as (name, unit) pairs, or None if it is not one."""
    if not isinstance(value, list) or len(value) > MAX_SENSORS:
        return None
    out = []
    for item in value:
        if not isinstance(item, dict):
            return None
        name, unit = item.get("name"), item.get("unit", "")
        if not isinstance(name, str) or not isinstance(unit, str) or len(name) > MAX_NAME_CHARS:
            return None
        if channel_name_problem(name) is not None:
            return None
        out.append((name, unit[:40]))
    return out


@dataclass
class RigRecording:
    """What a scan found of one rig.

    Attributes:
        rig: the rig id.
        ticks: ticks of the rig's first run (until a tick whose ``tick`` or ``t`` goes back: the
            daemon restarted); these are what a replay plays.
        ticks_total: ticks of the rig in the whole file.
        runs: runs of the daemon seen (1 + restarts).
        first_t: the first tick's ``t`` (s on the recorded loop clock), NaN before a tick.
        second_t: the second tick's ``t`` (s), or NaN with a single tick.
        tick_fields: the sensor fields of the first tick (:func:`sensor_fields`).
        status_sensors: the ``sensors`` of the rig's first status, or None (none, or no such list).
        status_rig_kind: the ``rig_kind`` of the rig's first status, or None.
        sensors: (name, unit) of each sensor field, in the ticks' order.
        units_from: where the units came from: ``status`` or ``ticks`` (unknown, empty).
        rig_kind: the rig kind (``beam``, ``gripper``) or None if the recording does not tell it.
        rig_kind_from: ``status``, ``sensors`` (the built-in rigs' sensor names) or ``unknown``.
        resumed_from: the checkpoint the recorded run started from (its ``resumed`` event), if any.
    """

    rig: str
    ticks: int = 0
    ticks_total: int = 0
    runs: int = 0
    first_t: float = math.nan
    second_t: float = math.nan
    tick_fields: list[str] = field(default_factory=list)
    status_sensors: list[tuple[str, str]] | None = None
    status_rig_kind: str | None = None
    has_status: bool = False
    sensors: list[tuple[str, str]] = field(default_factory=list)
    units_from: str = "ticks"
    rig_kind: str | None = None
    rig_kind_from: str = "unknown"
    resumed_from: str | None = None
    _last: tuple[float, int | None] | None = field(default=None, repr=False)

    def _count(self, payload: dict[str, Any]) -> None:
        when = tick_time(payload)
        if when is None:
            return
        self.ticks_total += 1
        if self._last is None:
            # Only names are kept of the first tick, not the tick: a scan holds little per rig.
            self.first_t, self.tick_fields, self.runs = when[0], sensor_fields(payload), 1
        elif goes_back(self._last, when):
            self.runs += 1
        if self.runs == 1:
            self.ticks += 1
            if self.ticks == 2:
                self.second_t = when[0]
        self._last = when

    def _settle(self) -> None:
        """Names and units of the sensors, the rig kind: from the status where it agrees with the
        ticks (the status of a daemon restarted with another config may not), else the ticks."""
        names = self.tick_fields
        named = self.status_sensors
        if named is not None and [n for n, _ in named] == names:
            self.sensors, self.units_from = named, "status"
        else:
            self.sensors, self.units_from = [(n, "") for n in names], "ticks"
        kind = self.status_rig_kind
        if kind in _RIG_KINDS:
            self.rig_kind, self.rig_kind_from = kind, "status"
        elif {"ball_position_m", "beam_angle_rad"} <= set(names):
            self.rig_kind, self.rig_kind_from = "beam", "sensors"
        elif {"slip_mm_s", "force_mN"} <= set(names):
            self.rig_kind, self.rig_kind_from = "gripper", "sensors"


@dataclass
class Scan:
    """One pass over a recording: each rig's :class:`RigRecording`, and how far the file read."""

    reader: RecordingReader
    rigs: dict[str, RigRecording]

    def select(self, rig: str | None) -> RigRecording:
        """The rig ``rig`` (None: the only rig with ticks).

        Raises:
            RecordingError: no ticks of ``rig``, no ticks at all, or several rigs and no ``rig``.
        """
        with_ticks = sorted(r for r, info in self.rigs.items() if info.ticks)
        where = self.reader.path
        reader = self.reader
        cut = ""
        if reader.truncated is not None:
            at = f"{reader.read_bytes} of {reader.size_bytes}"
            cut = f" (truncated or corrupt after byte {at}: {reader.truncated})"
        if rig is None:
            if len(with_ticks) == 1:
                return self.rigs[with_ticks[0]]
            if not with_ticks:
                raise RecordingError(f"{where}: no ticks (hil/<rig>/telemetry) in the recording{cut}")
            raise RecordingError(
                f"{where}: ticks of several rigs ({', '.join(with_ticks)}): say which one (rig = ...)"
            )
        if rig not in with_ticks:
            others = f" (ticks of: {', '.join(with_ticks)})" if with_ticks else ""
            raise RecordingError(f"{where}: no ticks of rig {rig!r} in the recording{others}{cut}")
        return self.rigs[rig]

    @property
    def truncated(self) -> str | None:
        return self.reader.truncated


def scan(path: Path) -> Scan:
    """Read the recording once and sum up each rig (its first :data:`MAX_RIGS` rigs).

    Raises:
        RecordingError: the file cannot be read or is not MCAP.
    """
    reader = RecordingReader(Path(path))
    rigs: dict[str, RigRecording] = {}
    for message in reader.messages():
        info = rigs.get(message.rig)
        if info is None:
            if len(rigs) >= MAX_RIGS:
                continue
            info = rigs[message.rig] = RigRecording(message.rig)
        payload = message.payload
        if message.kind == "telemetry":
            info._count(payload)
        elif message.kind == "status" and not info.has_status:
            info.has_status = True
            info.status_sensors = _channels(payload.get("sensors"))
            kind = payload.get("rig_kind")
            info.status_rig_kind = kind if isinstance(kind, str) and kind in _RIG_KINDS else None
        elif message.kind == "event" and info.resumed_from is None and payload.get("kind") == "resumed":
            detail = payload.get("detail")
            where = detail.get("path") if isinstance(detail, dict) else None
            if isinstance(where, str):
                info.resumed_from = where[:MAX_TEXT]
    for info in rigs.values():
        info._settle()
    return Scan(reader, rigs)


def ticks(
    reader: RecordingReader, rig: str, *, first_run_only: bool = False
) -> Generator[dict[str, Any], None, None]:
    """The telemetry payloads of ``rig`` that are ticks (:func:`tick_time`), in file order; with
    ``first_run_only`` up to the first that goes back in ``tick`` or ``t`` (a restarted daemon).

    Raises:
        RecordingError: as :meth:`RecordingReader.messages`.
    """
    last: tuple[float, int | None] | None = None
    messages = reader.messages()
    try:
        for message in messages:
            if message.rig != rig or message.kind != "telemetry":
                continue
            when = tick_time(message.payload)
            if when is None:
                continue
            if first_run_only and goes_back(last, when):
                return
            last = when
            yield message.payload
    finally:
        messages.close()  # the file, now, not when the generator is collected


__all__ = [
    "KINDS",
    "MAX_CHUNK_BYTES",
    "MAX_MESSAGE_BYTES",
    "MAX_RECORD_BYTES",
    "HilMessage",
    "RecordingReader",
    "RigRecording",
    "Scan",
    "goes_back",
    "number",
    "scan",
    "sensor_fields",
    "tick_time",
    "ticks",
]
