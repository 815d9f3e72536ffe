"""A rig's ticks read back from an MCAP recording (``hil run --record`` or ``hil record``).

The file is untrusted: it is streamed by the replay backend's reader
(:class:`sim_backends.recording.RecordingReader`: every record, chunk and message size the file
claims is capped, also while decompressing), anything that is not a tick of the rig is skipped, and a
truncated or damaged file yields the ticks before the damage with a note of how much was readable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import HilError
from hil.common.errors import RecordingError as HilRecordingError
from hil.common.tick_fields import TICK_FIELDS
from sim_backends.recording import RecordingReader

MAX_TICKS = 2_000_000  # ~28 h of the beam at 20 Hz


class RecordingError(HilError):
    """The recording cannot be used (missing, not MCAP, no ticks of the rig): one line."""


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


def _number(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def read_recording(path: Path, rig: str | None = None) -> Recording:
    """The ticks of ``rig`` (or of the only rig) in the MCAP file ``path``.

    Raises:
        RecordingError: the file is missing or not MCAP, holds ticks of several rigs and ``rig`` is
            None, or holds no tick of the rig.
    """
    reader = RecordingReader(Path(path))
    rows: dict[str, list[dict[str, Any]]] = {}
    status: dict[str, dict[str, Any]] = {}
    note = ""
    try:
        for message in reader.messages():  # streamed, every size the file claims capped
            if message.kind == "status":
                status.setdefault(message.rig, message.payload)
            elif message.kind == "telemetry":
                ticks = rows.setdefault(message.rig, [])
                if len(ticks) >= MAX_TICKS:
                    note = f"only the first {MAX_TICKS} ticks were read"
                    break
                ticks.append(message.payload)
    except HilRecordingError as exc:
        raise RecordingError(str(exc)) from None
    if reader.truncated is not None and not note:
        n = sum(len(v) for v in rows.values())
        note = f"damaged or truncated after {n} ticks ({reader.truncated}): used what was readable"
    if not rows:
        raise RecordingError(
            f"{path}: no hil/<rig>/telemetry ticks in it{(' (' + note + ')') if note else ''}"
        )
    if rig is None:
        if len(rows) > 1:
            raise RecordingError(f"{path}: ticks of several rigs ({', '.join(sorted(rows))}): say which")
        rig = next(iter(rows))
    if rig not in rows:
        raise RecordingError(f"{path}: no ticks of rig {rig!r} (it has {', '.join(sorted(rows))})")
    ticks = sorted(rows[rig], key=lambda r: _number(r.get("t")))
    names = _sensor_names(ticks[0], status.get(rig))
    t = np.array([_number(r.get("t")) for r in ticks])
    keep = np.isfinite(t)
    ticks = [r for r, k in zip(ticks, keep, strict=True) if k]
    units = {}
    for entry in (status.get(rig) or {}).get("sensors", []) or []:
        if isinstance(entry, dict) and isinstance(entry.get("name"), str):
            units[entry["name"]] = str(entry.get("unit", ""))
    return Recording(
        rig=rig,
        t=t[keep],
        command=np.array([_number(r.get("command")) for r in ticks]),
        sensors={name: np.array([_number(r.get(name)) for r in ticks]) for name in names},
        units=units,
        mode=[str(r.get("mode", "")) for r in ticks],
        safety=[tuple(str(s) for s in r.get("safety", []) or []) for r in ticks],
        note=note,
    )


def _sensor_names(first: dict[str, Any], status: dict[str, Any] | None) -> list[str]:
    """The sensors, in the status message's order when there is one, else the first tick's."""
    if status is not None:
        listed = [e.get("name") for e in status.get("sensors", []) or [] if isinstance(e, dict)]
        names = [n for n in listed if isinstance(n, str)]
        if names:
            return names
    return [k for k, v in first.items() if k not in TICK_FIELDS and (v is None or isinstance(v, int | float))]
