"""The ``telemetry`` message of one tick (docs/icd.md), as the Zenoh publisher sends it and as
``hil run --record`` writes it: each sensor a field named by its sensor, the estimate an object
``filtered`` keyed by the estimate's names."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from hil.common.tick_fields import channel_name_problem
from hil.core.ports import TickRow


def named(names: tuple[str, ...], values: list[float], spare: str) -> dict[str, float | None]:
    """``values`` by name (JSON has no NaN: a missing value goes out as null). Values beyond the
    names (a backend or filter that did not say what they are) are named ``<spare>_<index>``."""
    if len(values) != len(names):
        names = names[: len(values)] + tuple(f"{spare}_{i}" for i in range(len(names), len(values)))
    return {name: v if math.isfinite(v) else None for name, v in zip(names, values, strict=True)}


def checked_names(channels: Sequence[tuple[str, str]], what: str) -> tuple[str, ...]:
    """The names of ``channels``, refused (ValueError) unless each can be a field of the tick."""
    names = tuple(name for name, _unit in channels)
    for name in names:
        problem = channel_name_problem(name)
        if problem is not None:
            raise ValueError(f"telemetry: {what} name {problem}")
    if len(set(names)) != len(names):
        raise ValueError(f"telemetry: duplicate {what} names in {list(names)}")
    return names


def tick_message(row: TickRow, sensor_names: tuple[str, ...], state_names: tuple[str, ...]) -> dict[str, Any]:
    """The JSON-ready ``telemetry`` message of ``row`` (times in s and us, voltages in V)."""
    t, tick, obs, filtered, action, command, reward, failure, safety, lateness, _compute, mode = row
    return {
        "t": t,
        "tick": tick,
        **named(sensor_names, obs, "sensor"),
        "filtered": named(state_names, filtered, "x"),
        "action": action if math.isfinite(action) else None,
        "command": command,
        "reward": reward if math.isfinite(reward) else None,
        "failure": failure,
        "safety": list(safety),
        "lateness_us": round(lateness, 1),
        "mode": mode,
    }
