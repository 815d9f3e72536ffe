"""The fields of a telemetry tick (``hil/<rig>/telemetry``, docs/icd.md) and what a sensor may be named.

Each sensor reading is a field of the tick named by its sensor (``ball_position_m``), so that
Foxglove's plot paths (``/hil/<rig>/telemetry.ball_position_m``) and ``hil plot`` show names; a
sensor name therefore has to be a plain identifier and must not be one of the tick's own fields.
"""

from __future__ import annotations

import re

TICK_FIELDS: tuple[str, ...] = (
    "t",
    "tick",
    "filtered",
    "action",
    "command",
    "reward",
    "failure",
    "safety",
    "lateness_us",
    "mode",
)
"""The tick's fields besides the sensor readings."""

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def channel_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a sensor (or an estimate) in the tick, or None if it can."""
    if not _IDENTIFIER.match(name):
        return f"{name!r} is not a plain identifier (letters, digits and _, not starting with a digit)"
    if name in TICK_FIELDS:
        return f"{name!r} is a field of the telemetry tick itself ({', '.join(TICK_FIELDS)})"
    return None
