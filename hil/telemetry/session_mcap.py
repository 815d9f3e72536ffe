"""A lockstep session's ticks, episodes, events and status written to MCAP, as ``hil record`` does.

:class:`SessionFile` is a :class:`~hil.core.ports.TelemetrySink`: the session hands it what it would
publish on Zenoh, and it writes the same messages (:func:`hil.telemetry.tick_message.tick_message`,
the events as ``foxglove.Log``) through :class:`hil.telemetry.record.McapSink` on the channels
``hil/<rig>/telemetry``, ``status``, ``episode`` and ``event``. ``hil replay run --out`` writes a
replay's output with it, so that ``hil replay diff`` (and ``hil plot``, Foxglove) read a replay
and a recording alike.

It writes on the loop's thread, synchronously: it is meant for lockstep runs, where a tick waits
for nothing else (a rig's daemon publishes through :class:`hil.telemetry.publisher.Telemetry`,
whose queue never blocks the loop; ``hil run --record`` puts a queue and a writer thread in front
of it, :class:`hil.telemetry.run_recorder.RunRecorder`). Each message's ``log_time`` is its rig
time (the loop clock, ns), not a wall time, so that the same run writes the same messages (or,
with ``wall_clock``, the time it is written). The file is written as
``OUT.part`` and renamed to ``OUT`` by :meth:`SessionFile.close`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from hil.common.jsonsafe import jsonable
from hil.core.control import CommandInbox
from hil.core.ports import TickRow
from hil.telemetry.mcap_schema import rig_time_ns
from hil.telemetry.record import CHUNK_SIZE, McapSink
from hil.telemetry.tick_message import checked_names, tick_message


class SessionFile:
    """Writes one session's telemetry into ``out`` (see the module docstring).

    Args:
        out: the MCAP file to produce (its parent is created).
        rig_id: the rig id of the channels, ``hil/<rig_id>/...``.
        library: the writer name in the MCAP header.
        chunk_size: bytes of messages per MCAP chunk (what a killed run loses).
        wall_clock: each message's ``log_time`` is when it is written (ns since the epoch, as
            ``hil record`` logs), not its rig time: for a daemon recording itself in real time.

    Raises:
        OSError: ``out.part`` cannot be created.
    """

    def __init__(
        self,
        out: Path,
        rig_id: str,
        library: str = "hil-replay",
        chunk_size: int = CHUNK_SIZE,
        *,
        wall_clock: bool = False,
    ) -> None:
        self.out = Path(out)
        self.wall_clock = wall_clock
        self.rig_id = rig_id
        self.prefix = f"hil/{rig_id}"
        self.inbox = CommandInbox()  # no remote commands reach a file
        self.status_provider: Callable[[], dict[str, Any]] | None = None
        """The session's ``telemetry_status``: written once, before the first tick."""
        self.ticks = 0
        self._sensor_names: tuple[str, ...] = ()
        self._state_names: tuple[str, ...] = ()
        self._last_ns = 0
        self._status_written = False
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.part, "wb")  # noqa: SIM115 -- closed by close()
        self._sink = McapSink(self._file, library=library, chunk_size=chunk_size)

    @property
    def part(self) -> Path:
        """The file being written."""
        return self.out.with_name(self.out.name + ".part")

    # -- TelemetrySink -----------------------------------------------------------------------
    def describe(self, sensors: Sequence[tuple[str, str]], state: Sequence[tuple[str, str]]) -> None:
        """Name the ticks' sensor fields and ``filtered`` keys (as the publisher: ValueError for a
        name a tick cannot carry)."""
        self._sensor_names = checked_names(sensors, "sensor")
        self._state_names = checked_names(state, "estimate")

    def publish_tick(self, row: TickRow) -> None:
        """Write one tick (see :data:`hil.core.ports.TickRow`)."""
        if not self._status_written:
            self._write_status(row[0])
        payload = tick_message(row, self._sensor_names, self._state_names)
        self._write("telemetry", payload)
        self.ticks += 1

    def publish(self, kind: str, payload: dict[str, Any]) -> None:
        """Write an ``episode`` or ``event`` message."""
        self._write(kind, jsonable(payload))

    def commands_alive(self) -> bool:
        """False: a file answers no remote commands."""
        return False

    # -- the file ----------------------------------------------------------------------------
    def close(self, metadata: Mapping[str, str] | None = None) -> Path:
        """Finish the MCAP file (``metadata`` as MCAP metadata ``hil.record``) and rename it to
        :attr:`out`; returns :attr:`out`.

        Raises:
            OSError: the file cannot be written or renamed.
        """
        if not self._status_written:
            self._write_status(None)  # an empty run still says which sensors it would have had
        try:
            self._sink.finish(metadata)
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        os.replace(self.part, self.out)
        return self.out

    def abort(self) -> None:
        """Close the file without finishing it: ``OUT.part`` stays, readable as a truncated recording."""
        self._file.close()

    def _write_status(self, t: float | None) -> None:
        self._status_written = True
        status = self.status_provider() if self.status_provider is not None else {}
        payload = {"rig": self.rig_id, **status, "uptime_s": 0.0, "stats": None}
        if t is not None:
            self._last_ns = rig_time_ns({"t": t}) or self._last_ns
        self._write("status", jsonable(payload))

    def _write(self, kind: str, payload: dict[str, Any]) -> None:
        if self.wall_clock:
            log_ns = time.time_ns()  # publish_time stays the payload's rig time (McapSink)
        else:
            ns = rig_time_ns(payload)
            if ns is not None:
                self._last_ns = ns
            log_ns = self._last_ns
        self._sink.write(f"{self.prefix}/{kind}", json.dumps(payload, separators=(",", ":")).encode(), log_ns)


__all__ = ["SessionFile"]
