"""A rig's ticks read back from an MCAP recording (``hil run --record`` or ``hil record``).

The file is untrusted: it is read as the replay backend reads it (:mod:`sim_backends.recording`:
streamed, every record, chunk and message size the file claims capped, also while decompressing;
the rig chosen and its sensors named and united by one scan), anything that is not a tick of the rig
is skipped, and a truncated or damaged file yields the ticks before the damage with a note.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.common.errors import HilError
from hil.common.errors import RecordingError as HilRecordingError
from sim_backends.recording import number, scan, ticks

MAX_TICKS = 2_000_000  # ~28 h of the beam at 20 Hz


class RecordingError(HilError):
    """The recording cannot be used for identification (missing, not MCAP, no ticks of the rig,
    not exciting what a parameter needs): one line."""


@dataclass
class Recording:
    """The ticks of one rig, in time order.

    Attributes:
        rig: the rig id (``hil/<rig>/telemetry``).
        t: rig time of each tick, s.
        command: the voltage written at each tick (0 while the actuators were disabled), V.
        sensors: each sensor's readings by name (NaN where the tick had none), in its unit.
        units: each sensor's unit, from the recording's ``status`` message when it has one.
        mode: the control mode at each tick.
        safety: the supervisor's trips at each tick.
        note: what could not be read (empty for a whole file).
    """

    rig: str
    t: np.ndarray
    command: np.ndarray
    sensors: dict[str, np.ndarray]
    units: dict[str, str] = field(default_factory=dict)
    mode: list[str] = field(default_factory=list)
    safety: list[tuple[str, ...]] = field(default_factory=list)
    note: str = ""

    def __len__(self) -> int:
        return len(self.t)

    def slice(self, a: int, b: int) -> Recording:
        """Ticks ``a`` .. ``b - 1`` (the fit part, or the held-out end)."""
        return Recording(
            rig=self.rig, t=self.t[a:b], command=self.command[a:b],
            sensors={k: v[a:b] for k, v in self.sensors.items()}, units=self.units,
            mode=self.mode[a:b], safety=self.safety[a:b], note=self.note,
        )  # fmt: skip


def read_recording(path: Path, rig: str | None = None) -> Recording:
    """The ticks of ``rig`` (or of the only rig) in the MCAP file ``path``: its first run, as a
    replay plays it (a daemon restarted within one recording starts its ticks and time again).

    Raises:
        RecordingError: the file is missing or not MCAP, holds ticks of several rigs and ``rig`` is
            None, or holds no tick of the rig.
    """
    try:
        found = scan(Path(path))  # the replay's scan: each rig, its sensors and units, how far it read
        info = found.select(rig)
        names = [name for name, _unit in info.sensors]
        t: list[float] = []
        command: list[float] = []
        columns: dict[str, list[float]] = {name: [] for name in names}
        mode: list[str] = []
        safety: list[tuple[str, ...]] = []
        note = ""
        for tick in ticks(found.reader, info.rig, first_run_only=True):
            if len(t) >= MAX_TICKS:
                note = f"only the first {MAX_TICKS} ticks were read"
                break
            t.append(number(tick.get("t")))
            command.append(number(tick.get("command")))
            for name in names:
                columns[name].append(number(tick.get(name)))
            mode.append(str(tick.get("mode", "")))
            trips = tick.get("safety")
            safety.append(tuple(str(s) for s in trips) if isinstance(trips, list) else ())
    except HilRecordingError as exc:
        raise RecordingError(str(exc)) from None
    if found.reader.truncated is not None and not note:
        note = f"damaged or truncated after {len(t)} ticks ({found.reader.truncated}): used what was readable"
    return Recording(
        rig=info.rig,
        t=np.array(t),
        command=np.array(command),
        sensors={name: np.array(values) for name, values in columns.items()},
        units={name: unit for name, unit in info.sensors if unit},
        mode=mode,
        safety=safety,
        note=note,
    )
