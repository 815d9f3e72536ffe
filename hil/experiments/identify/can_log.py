"""A rig's ticks read back from a CAN log (``hil run --record-can FILE``, or any bus logger's file).

A CAN log holds frames, not ticks. The rig's ``[backend]`` (``kind = "can"``) says what the frames
mean: :func:`read_can_log` decodes them with the CAN driver itself (:class:`~drivers.can.CanBackend`
built from the config but never opened: its DBC, its CRC and counter checks, its mapping of signals
to sensors and actuators), so a log is read exactly as the daemon read the bus.

Each frame of the command message (the beam's ``BEAM_COMMAND``, host -> rig) is a tick: its
timestamp, its command, and the sensors of the latest sensor frames before it, which is what the
daemon had read when it decided. The file is untrusted: the frames read are capped
(:data:`MAX_FRAMES`), a BLF object larger than any writer's container is refused, a frame the
driver would reject is skipped and counted, and a truncated or damaged file yields the ticks before
the damage with a note.

Formats are python-can's readers (``can.LogReader``), chosen by extension: ``.blf``, ``.asc``,
``.log``, ``.csv``, ``.trc``, ``.db``, ``.mf4`` (with asammdf), each also gzipped (``.asc.gz``).
"""

from __future__ import annotations

import io
import math
from array import array
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, cast

import can
import numpy as np
from can.io.generic import MessageReader

from drivers.can import CanBackend, DecodedFrame
from hil.common.errors import BackendError
from hil.config import HilConfig
from hil.config.drivers import CanBackendConfig
from hil.core.clock import VirtualClock
from hil.experiments.identify.recording import MAX_TICKS, Recording, RecordingError, read_recording

MAX_FRAMES = 5_000_000
"""Frames read at most (~10 h of the beam's 130 frames/s); the rest of a larger file is left out."""
MAX_BLF_OBJECT_BYTES = 1 << 18
"""Largest BLF object read, bytes. python-can's reader reads each object whole and inflates a
container in one go, so an object's claimed size is what bounds memory; writers emit containers of
128 KiB (python-can's and Vector's default), so 256 KiB leaves room without trusting the header."""

MCAP_SUFFIX = ".mcap"


def can_log_format(path: Path) -> str | None:
    """The python-can log format of ``path`` by its extension (``".blf"``; ``".asc"`` also for
    ``x.asc.gz``), or None if python-can has no reader for it."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes.pop()
    if suffixes and suffixes[-1] in can.io.MESSAGE_READERS:
        return suffixes[-1]
    return None


def formats_text() -> str:
    """The formats :func:`read_ticks` reads, for an error message."""
    logs = ", ".join(sorted(can.io.MESSAGE_READERS))
    return f"{MCAP_SUFFIX} (hil's recording) or a CAN log ({logs}, also gzipped)"


def read_ticks(path: Path, config: HilConfig, rig: str | None = None) -> Recording:
    """The ticks of ``path``: an MCAP recording (:func:`read_recording`, ``rig`` chooses among
    several) or a CAN log (:func:`read_can_log`), by its extension.

    Raises:
        RecordingError: one line, for an extension that is neither, a CAN log with a config whose
            backend is not CAN, or whatever the reader raises.
    """
    if path.suffix.lower() == MCAP_SUFFIX:
        return read_recording(path, rig)
    if can_log_format(path) is None:
        raise RecordingError(f"{path}: not a recording hil identify reads: {formats_text()}")
    return read_can_log(path, config)


class _BoundedReads(io.BufferedIOBase):
    """A binary file whose single reads are capped at ``limit`` bytes (raising beyond it)."""

    def __init__(self, raw: BinaryIO, limit: int) -> None:
        super().__init__()
        self._raw = raw
        self._limit = limit

    def readable(self) -> bool:
        return True

    def read(self, size: int | None = -1, /) -> bytes:
        if size is None or size < 0 or size > self._limit:
            raise ValueError(f"an object of {size} bytes, beyond any writer's container ({self._limit})")
        return self._raw.read(size)

    def close(self) -> None:
        self._raw.close()
        super().close()


def _open(path: Path, fmt: str) -> MessageReader:
    """python-can's reader of ``path`` (BLF through :class:`_BoundedReads`).

    Raises:
        RecordingError: the file is missing or its reader refuses it (no header, unknown format, a
            reader that needs a package that is not installed).
    """
    if not path.is_file():  # the sqlite reader would create a missing .db
        raise RecordingError(f"{path}: no such file")
    try:
        if fmt == ".blf" and path.suffix.lower() == ".blf":
            bounded = _BoundedReads(path.open("rb"), MAX_BLF_OBJECT_BYTES)
            return can.BLFReader(cast(BinaryIO, bounded))  # a binary file; typed as BinaryIO there
        return can.LogReader(path)
    except Exception as exc:  # python-can's readers raise their own parse errors, struct.error, OSError...
        raise RecordingError(f"{path}: not a readable {fmt} CAN log ({_describe(exc)})") from None


ASC_END = b"End TriggerBlock"


def _incomplete(reader: MessageReader, path: Path) -> str | None:
    """Why a log whose readers stop quietly at a cut looks cut, or None: a BLF whose size is not the
    one its header gives (its writer writes the size when it closes the file), an ASC without the
    ``End TriggerBlock`` its writer closes it with. Other formats carry no such mark."""
    suffix = path.suffix.lower()
    if suffix == ".blf" and isinstance(reader, can.BLFReader):
        claimed, actual = reader.file_size, path.stat().st_size
        if actual != claimed:
            return f"its header claims {claimed} bytes, it has {actual}: cut, or not closed by its writer"
    elif suffix == ".asc":
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - 64))
            if ASC_END not in f.read():
                return f"no {ASC_END.decode()} at its end: cut, or not closed by its writer"
    return None


def _describe(exc: BaseException) -> str:
    """``exc`` in one line (``struct.error`` and ``zlib.error`` named with their module)."""
    name = type(exc).__name__
    if name == "error":
        name = f"{type(exc).__module__}.{name}"
    text = " ".join(str(exc).split())
    return f"{name}: {text}" if text else name


def _frames(reader: MessageReader, damage: list[str]) -> Iterator[can.Message]:
    """The reader's frames until it fails; the failure is appended to ``damage``."""
    try:
        yield from reader
    except Exception as exc:  # a damaged file: struct.error, BLFParseError, zlib.error, EOFError, ...
        damage.append(_describe(exc))


def read_can_log(path: Path, config: HilConfig) -> Recording:
    """The ticks of the CAN log ``path``, decoded as ``config``'s CAN backend decodes its bus.

    One tick per accepted frame of the command message, in timestamp order: ``t`` its timestamp,
    s since the first tick's (a log's own time base is often the epoch, ~1.7e9 s, where a float
    resolves only 0.2 us: finer than that is what the fit's sample alignment relies on), ``command``
    its first actuator's value (V for the beam; 0 where the enable signal is 0), ``sensors`` every
    sensor's value (in its unit) from the latest accepted frame of its message before the tick, NaN
    before the first. Frames are decoded in file order (the order the driver saw them, which its
    counter check depends on) and then sorted by timestamp (equal ones keep file order). ``units``
    are the backend's (the DBC's, or the config's where it gives one); ``mode`` and ``safety`` are
    not on the bus and stay empty; ``rig`` is ``config.rig.id``.

    Raises:
        RecordingError: one line: the config's backend is not CAN or does not fit its DBC, the file
            is missing or not a log of its format, or it holds no accepted command frame ("no
            BEAM_COMMAND frames: ...").
    """
    backend_config = config.backend
    if not isinstance(backend_config, CanBackendConfig):
        raise RecordingError(
            f'{path}: a CAN log needs a config with a CAN backend ([backend] kind = "can"), '
            f"not {backend_config.kind!r}"
        )
    fmt = can_log_format(path)
    if fmt is None:
        raise RecordingError(f"{path}: not a CAN log python-can reads: {formats_text()}")
    try:
        # Never opened: no bus, no threads; only its DBC, its codec and its channel mapping.
        backend = CanBackend(backend_config, clock=VirtualClock())
    except BackendError as exc:
        raise RecordingError(str(exc)) from None
    command_message = backend.command_message
    if command_message is None:
        raise RecordingError(f"{path}: the config's CAN backend maps no actuator: no command frames to read")
    names = [c.name for c in backend.spec.sensors]
    units = {c.name: c.unit for c in backend.spec.sensors if c.unit}
    # Which sensors each sensor message feeds: a frame updates only those.
    sensor_messages = [s.message for s in backend_config.sensors]
    feeds = {m: np.array([n == m for n in sensor_messages]) for m in set(sensor_messages)}
    messages = sorted(feeds)
    index = {m: i for i, m in enumerate(messages)}
    codec = backend.codec

    # Decoded frames, compactly (a log may hold millions): timestamp, kind (-1 command, else the
    # index of the sensor message) and one row of values per frame (the command in the first column).
    stamps = array("d")
    kinds = array("b")
    rows = array("d")
    width = max(len(names), 1)
    pad = [math.nan] * width
    error_frames = bad_time = read = 0
    damage: list[str] = []
    stopped = ""
    reader = _open(path, fmt)
    try:
        cut = _incomplete(reader, path)
        for msg in _frames(reader, damage):
            if read >= MAX_FRAMES:
                stopped = f"only the first {MAX_FRAMES} frames were read"
                break
            read += 1
            if msg.is_error_frame:  # bus trouble the log kept: the driver counts it, it carries no signal
                error_frames += 1
                continue
            frame: DecodedFrame | None = codec.decode(msg)
            if frame is None:
                continue
            if not math.isfinite(msg.timestamp):
                bad_time += 1
                continue
            if frame.name == command_message:
                values, enable = backend.command_values(frame)
                kinds.append(-1)
                rows.extend([float(values[0]) if enable else 0.0, *pad[1:]])
            elif frame.name in feeds:
                kinds.append(index[frame.name])
                rows.extend(backend.sensor_values({frame.name: frame}).tolist())
            else:
                continue  # the heartbeat and other traffic: no sensor of the tick
            stamps.append(float(msg.timestamp))
    finally:
        reader.stop()

    t_all = np.frombuffer(stamps, dtype=float)
    kind_all = np.frombuffer(kinds, dtype=np.int8)
    row_all = np.frombuffer(rows, dtype=float).reshape(-1, width)
    order = np.argsort(t_all, kind="stable")
    is_command = kind_all[order] == -1
    if not is_command.any():
        rejected = ", ".join(f"{k} {n}" for k, n in sorted(codec.rejected.items()) if n)
        raise RecordingError(
            f"no {command_message} frames: {path} ({fmt}) holds {read} frames"
            + (f" (rejected: {rejected})" if rejected else "")
            + (f"; unreadable after them: {damage[0]}" if damage else "")
        )

    t: list[float] = []
    command: list[float] = []
    columns: list[list[float]] = [[] for _ in names]
    current = np.full(len(names), math.nan)
    for i in order:
        kind = int(kind_all[i])
        if kind >= 0:
            mask = feeds[messages[kind]]
            current[mask] = row_all[i, : len(names)][mask]
            continue
        if len(t) >= MAX_TICKS:
            stopped = stopped or f"only the first {MAX_TICKS} ticks were read"
            break
        t.append(float(t_all[i]))
        command.append(float(row_all[i, 0]))
        for column, value in zip(columns, current.tolist(), strict=True):
            column.append(value)

    notes = []
    if stopped:
        notes.append(stopped)
    problem = damage[0] if damage else cut
    if problem is not None:
        notes.append(f"damaged or truncated after {read} frames ({problem}): used what was readable")
    skipped = Counter({k: n for k, n in codec.rejected.items() if k != "unknown_id" and n})
    if skipped:
        detail = ", ".join(f"{k} {n}" for k, n in sorted(skipped.items()))
        notes.append(f"skipped {sum(skipped.values())} frames the driver rejects ({detail})")
    if error_frames:
        notes.append(f"{error_frames} error frames")
    if bad_time:
        notes.append(f"skipped {bad_time} frames without a finite timestamp")
    t_ticks = np.array(t)
    return Recording(
        rig=config.rig.id,
        t=t_ticks - t_ticks[0],
        command=np.array(command),
        sensors={name: np.array(values) for name, values in zip(names, columns, strict=True)},
        units=units,
        mode=[""] * len(t),
        safety=[()] * len(t),
        note="; ".join(notes),
    )
