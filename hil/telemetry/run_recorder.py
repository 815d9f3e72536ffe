"""``hil run --record PATH.mcap``: the daemon's own ticks, events and status in MCAP, with no network.

The file is what ``hil record`` writes for this rig (docs/icd.md: channels ``hil/<rig>/telemetry``
every tick, ``hil/<rig>/event``, ``hil/<rig>/episode``, and ``hil/<rig>/status`` once, which names
every sensor and estimate with its unit), so ``hil plot``, Foxglove, ``hil replay diff`` and
``hil identify`` read either. Every tick is recorded at full float precision (JSON floats are
written with ``repr``).

The loop only appends to a queue; a writer thread hands it to a
:class:`hil.telemetry.session_mcap.SessionFile` (the replay's writer, here with wall-clock
``log_time``), into ``PATH.part``, renamed to ``PATH`` when the run ends (a killed run leaves the
``.part`` file with all but its open chunk of about 80 ticks). In real time a full queue drops
ticks (counted: the loop never waits for a disk); in lockstep the loop waits for room instead, so a
lockstep recording has every tick.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil.common.errors import HilError
from hil.core.control import CommandInbox
from hil.core.ports import TickRow
from hil.telemetry.session_mcap import SessionFile

QUEUE_TICKS = 100_000  # ~1.5 h of the beam at 20 Hz; ~20 MB of tuples at most
CHUNK_BYTES = 32 * 1024  # ~80 ticks: what a killed run loses (hil record's chunks are 256 KiB)
WRITER_POLL_S = 0.05


class RunRecorder:
    """The session's ticks into one MCAP file (a :class:`hil.core.ports.TelemetrySink`).

    Args:
        path: the MCAP file to write; its folder is made; ``path`` + ``.part`` while recording.
        rig_id: the rig's id (the ``hil/<rig>/...`` keys).
        lockstep: wait for room in the queue instead of dropping (no real-time deadline to keep).
        status: called by the writer thread before the first tick: the ``status`` message.

    Raises:
        HilError: if the file cannot be created (one line).
    """

    def __init__(
        self,
        path: Path,
        rig_id: str,
        *,
        lockstep: bool = False,
        status: Callable[[], dict[str, Any]] | None = None,
        queue_ticks: int = QUEUE_TICKS,
    ) -> None:
        self.path = Path(path)
        self.rig_id = rig_id
        self.lockstep = lockstep
        self.status_provider = status
        self.inbox = CommandInbox()  # never fed: a recording takes no commands
        self._ticks: deque[TickRow] = deque()
        self._other: deque[tuple[str, dict[str, Any]]] = deque()
        self._maxlen = queue_ticks
        self._room = threading.Condition()
        self.dropped = 0
        self.error: str | None = None
        self._stop = threading.Event()
        try:
            self._file = SessionFile(
                self.path, rig_id, library="hil-run", chunk_size=CHUNK_BYTES, wall_clock=True
            )
        except OSError as exc:
            raise HilError(f"cannot record to {self.path}: {exc.strerror or exc}") from exc
        self._thread = threading.Thread(target=self._run, name="hil-run-record", daemon=True)

    @property
    def part(self) -> Path:
        """The file being written."""
        return self._file.part

    @property
    def written(self) -> int:
        """Ticks written so far."""
        return self._file.ticks

    # -- what the session calls (cheap) --------------------------------------------------------
    def describe(self, sensors: Sequence[tuple[str, str]], state: Sequence[tuple[str, str]]) -> None:
        """Name the ticks' values as telemetry does (ValueError for a name a tick cannot carry);
        called before :meth:`start`, so the writer thread has not begun."""
        self._file.describe(sensors, state)

    def publish_tick(self, row: TickRow) -> None:
        """Queue one tick; in real time a full queue drops it (counted), in lockstep it waits."""
        if len(self._ticks) >= self._maxlen:
            if not self.lockstep or not self._thread.is_alive():
                self.dropped += 1
                return
            with self._room:
                while len(self._ticks) >= self._maxlen and self._thread.is_alive():
                    self._room.wait(WRITER_POLL_S)
        self._ticks.append(row)

    def publish(self, kind: str, payload: dict[str, Any]) -> None:
        """Queue an ``event`` or ``episode`` message."""
        self._other.append((kind, payload))

    def commands_alive(self) -> bool:
        """A recording serves no commands, so none can be down."""
        return True

    # -- life cycle ------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Write what is queued, finish the MCAP and rename it into place (idempotent).

        Raises:
            HilError: if the file could not be written (the ``.part`` file is left as it is).
        """
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        else:
            self._drain()  # never started (a run that stopped before its first tick)
        if self.error is None:
            try:
                self._file.close({"rig": self.rig_id, "dropped": str(self.dropped)})
            except OSError as exc:
                self.error = f"cannot write {self.part}: {exc.strerror or exc}"
        else:
            self._file.abort()
        if self.error is not None:
            raise HilError(f"recording {self.path} incomplete: {self.error}")

    def stats(self) -> dict[str, Any]:
        return {"path": str(self.path), "ticks": self.written, "dropped": self.dropped, "error": self.error}

    # -- the writer thread -----------------------------------------------------------------------
    def _drain(self) -> None:
        if self.error is not None:
            self._ticks.clear()
            self._other.clear()
            return
        file = self._file
        file.status_provider = self.status_provider
        try:
            while self._other:
                kind, payload = self._other.popleft()
                file.publish(kind, payload)
            while self._ticks:
                file.publish_tick(self._ticks.popleft())
                if self.lockstep and len(self._ticks) < self._maxlen // 2:
                    with self._room:
                        self._room.notify_all()
        except OSError as exc:  # a full disk: stop writing, keep the loop running, say so at the end
            self.error = f"{exc.strerror or exc}"

    def _run(self) -> None:
        while not self._stop.is_set():
            self._drain()
            self._stop.wait(WRITER_POLL_S)
        self._drain()
        with self._room:
            self._room.notify_all()


class TeeSink:
    """Two telemetry sinks as one: the Zenoh publisher (commands come through it) and a recorder."""

    def __init__(self, first: Any, second: Any) -> None:
        self.first, self.second = first, second
        self.inbox = first.inbox

    def describe(self, sensors: Sequence[tuple[str, str]], state: Sequence[tuple[str, str]]) -> None:
        self.first.describe(sensors, state)
        self.second.describe(sensors, state)

    def publish_tick(self, row: TickRow) -> None:
        self.first.publish_tick(row)
        self.second.publish_tick(row)

    def publish(self, kind: str, payload: dict[str, Any]) -> None:
        self.first.publish(kind, payload)
        self.second.publish(kind, payload)

    def commands_alive(self) -> bool:
        return bool(self.first.commands_alive())
