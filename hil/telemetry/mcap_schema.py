"""What ``hil record`` writes into MCAP: a JSON Schema per message kind (so that Foxglove offers each
sensor by name as a plot path), events as ``foxglove.Log``, the rig's time as ``publish_time``, and
payloads made strict JSON (NaN becomes null, as JSON.parse demands)."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

JSON_ENCODING = "json"
RAW_ENCODING = "application/octet-stream"
PROFILE = ""  # no MCAP profile: json + jsonschema are well-known without one
LIBRARY = "hil-record"

_JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
_MODES = ["inactive", "active", "fault", "estop"]
_NUMBER = {"type": "number"}
_INTEGER = {"type": "integer"}
_STRING = {"type": "string"}
_NULLABLE_NUMBER = {"type": ["number", "null"]}  # NaN travels as null
_CHANNELS = {
    "type": "array",
    "items": {
        "type": "object",
        "properties": {"name": _STRING, "unit": _STRING},
        "required": ["name", "unit"],
    },
}
_PERCENTILES = {
    "type": "object",
    "properties": {q: {"type": ["number", "null"]} for q in ("p50", "p99", "max")},
    "required": ["p50", "p99", "max"],
}


def _schema(title: str, description: str, properties: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {
        "$schema": _JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
    }


_STATS_PROPERTIES: dict[str, Any] = {
    "t": {"type": "number", "description": "loop clock, s"},
    "ticks": _INTEGER,
    "tick_rate_hz": _NUMBER,
    "failures": _INTEGER,
    "longest_run_ticks": _INTEGER,
    "mode": {"type": "string", "enum": _MODES},
    "loop": {
        "type": "object",
        "properties": {"lateness_us": _PERCENTILES, "compute_us": _PERCENTILES, "overruns": _INTEGER},
        "required": ["lateness_us", "compute_us", "overruns"],
    },
    "frames_rejected": _INTEGER,
    "learner": {"type": "object", "description": "the learner's own statistics"},
    "model": {
        "type": ["object", "null"],
        "description": "the drift watch: per measured channel the window's NIS mean and bias, and whether "
        "the filter's model fits (null: a filter without a model)",
    },
    "telemetry": {
        "type": "object",
        "properties": {"queued": _INTEGER, "published": _INTEGER, "dropped": _INTEGER},
        "required": ["queued", "published", "dropped"],
    },
}

_TELEMETRY_PROPERTIES: dict[str, Any] = {
    "t": {"type": "number", "description": "the rig's loop clock, s"},
    "tick": _INTEGER,
    "filtered": {
        "type": "object",
        "description": "the state estimate by name (units: 'state' of hil/<rig>/status; NaN as null)",
        "additionalProperties": _NULLABLE_NUMBER,
    },
    "action": {"type": ["number", "null"], "description": "the request, V"},
    "command": {"type": "number", "description": "the command written, V"},
    "reward": _NULLABLE_NUMBER,
    "failure": {"type": "boolean"},
    "safety": {"type": "array", "items": _STRING, "description": "active trips"},
    "lateness_us": {"type": "number", "description": "tick start lateness, us"},
    "mode": {"type": "string", "enum": _MODES},
}
_SENSOR_FIELD = {
    **_NULLABLE_NUMBER,
    "description": "a sensor reading, named by its sensor, in its unit ('sensors' of hil/<rig>/status; "
    "NaN as null)",
}
_ESTIMATE_FIELD = {
    **_NULLABLE_NUMBER,
    "description": "an estimate, in its unit ('state' of hil/<rig>/status)",
}

LOG_LEVELS = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
"""foxglove.LogLevel: the value of a level is its index here."""
_ERROR_EVENTS = frozenset(
    {"fault", "checkpoint_failed", "checkpoint_corrupt", "estop_marker_failed", "command_thread_restarted"}
)
_WARNING_EVENTS = frozenset({"estop", "estop_restored", "command_refused", "model_drift"})

LOG_SCHEMA: dict[str, Any] = {
    "$schema": _JSON_SCHEMA_DIALECT,
    "title": "foxglove.Log",
    "description": "A log message: hil/<rig>/event as Foxglove's log message (kind and detail are hil's)",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "the event's time on the rig's loop clock",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": name, "const": value} for value, name in enumerate(LOG_LEVELS)],
        },
        "message": {"type": "string", "description": "the event's kind and detail"},
        "name": {"type": "string", "description": "the rig id"},
        "file": {"type": "string", "description": "always empty: events come from no source line"},
        "line": {"type": "integer", "minimum": 0, "description": "always 0"},
        "kind": {"type": "string", "description": "hil: the event's kind, as published"},
        "detail": {"type": "object", "description": "hil: the event's detail, as published"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
"""Foxglove's ``foxglove.Log`` JSON schema, with hil's ``kind`` and ``detail`` (an event as published)."""

SCHEMAS: dict[str, dict[str, Any]] = {
    "telemetry": {
        **_schema(
            "hil.Telemetry",
            "hil/<rig>/telemetry: one control tick; the other fields are the sensor readings, each "
            "named by its sensor",
            _TELEMETRY_PROPERTIES,
            list(_TELEMETRY_PROPERTIES),
        ),
        "additionalProperties": _SENSOR_FIELD,
    },
    "episode": _schema(
        "hil.Episode",
        "hil/<rig>/episode: an episode ended (a failure)",
        {"index": _INTEGER, "ticks": _INTEGER, "return": _NUMBER, "cause": _STRING},
        ["index", "ticks", "return", "cause"],
    ),
    "event": LOG_SCHEMA,
    "stats": _schema(
        "hil.Stats",
        "hil/<rig>/stats: loop and learner statistics, 1 Hz",
        _STATS_PROPERTIES,
        [k for k in _STATS_PROPERTIES if k != "model"],  # recordings from before the drift watch have none
    ),
    "status": _schema(
        "hil.Status",
        "hil/<rig>/status: the daemon's reply to a status query",
        {
            "rig": _STRING,
            "mode": {"type": "string", "enum": _MODES},
            "config_digest": _STRING,
            "rig_kind": {
                "type": "string",
                "description": "the rig kind (beam, gripper): what a replay needs",
            },
            "uptime_s": _NUMBER,
            # properties/required apply only to objects in JSON Schema, so this also admits null
            "stats": {"type": ["object", "null"], "properties": _STATS_PROPERTIES, "required": []},
            "sensors": {**_CHANNELS, "description": "name and unit of each sensor field of the ticks"},
            "state": {**_CHANNELS, "description": "name and unit of each key of the ticks' filtered"},
        },
        ["rig", "mode", "config_digest", "uptime_s", "stats"],
    ),
    "alive": _schema(
        "hil.Alive",
        "hil/<rig>/alive: the daemon's liveliness token appeared (true) or went (false)",
        {"alive": {"type": "boolean"}},
        ["alive"],
    ),
}
"""JSON Schema (draft 2020-12) of each message kind, by the last chunk of its key ``hil/<rig>/<kind>``
(events as recorded: :data:`LOG_SCHEMA`). A telemetry channel's own schema is
:func:`telemetry_schema` of its first tick."""


def telemetry_schema(first: Any) -> dict[str, Any]:
    """The schema of a telemetry channel whose first tick is ``first``: :data:`SCHEMAS` ``["telemetry"]``
    with the tick's sensor fields and ``filtered`` keys named, so that tools offer them as paths. Later
    ticks with other sensors (a daemon restarted with another config) still validate."""
    schema = copy.deepcopy(SCHEMAS["telemetry"])
    if not isinstance(first, dict):
        return schema
    properties = schema["properties"]
    for name in first:
        if name not in properties:
            properties[name] = dict(_SENSOR_FIELD)
    filtered = first.get("filtered")
    if isinstance(filtered, dict):
        properties["filtered"]["properties"] = {str(name): dict(_ESTIMATE_FIELD) for name in filtered}
    return schema


def log_level(kind: str, detail: Any) -> int:
    """The foxglove.LogLevel of an event: ERROR for faults, a corrupt checkpoint, what was not written
    and a restarted command thread; WARNING for e-stops, refused commands, a model that no longer
    fits (``model_drift``) and a mode change to fault or estop; else INFO."""
    if kind in _ERROR_EVENTS:
        return LOG_LEVELS.index("ERROR")
    if kind in _WARNING_EVENTS or (
        kind == "mode" and isinstance(detail, dict) and detail.get("mode") in ("fault", "estop")
    ):
        return LOG_LEVELS.index("WARNING")
    return LOG_LEVELS.index("INFO")


def event_as_log(rig: str, event: dict[str, Any], fallback_ns: int) -> dict[str, Any]:
    """An event payload (``t``, ``kind``, ``detail``) of ``rig`` as a ``foxglove.Log`` message; its
    timestamp is the event's ``t`` (the rig's loop clock, s), or ``fallback_ns`` without one."""
    kind = str(event.get("kind", "?"))
    detail = event.get("detail")
    ns = rig_time_ns(event)
    sec, nsec = divmod(fallback_ns if ns is None else ns, 1_000_000_000)
    if isinstance(detail, dict) and detail:
        text = ", ".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in detail.items())
        message = f"{kind}: {text}"
    else:
        message = kind
    log: dict[str, Any] = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": log_level(kind, detail),
        "message": message,
        "name": rig,
        "file": "",
        "line": 0,
        "kind": kind,
    }
    if isinstance(detail, dict):
        log["detail"] = detail
    return log


def rig_time_ns(payload: Any) -> int | None:
    """A payload's ``t`` (the rig's loop clock, s) in ns, or None without a finite, non-negative one."""
    t = payload.get("t") if isinstance(payload, dict) else None
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        return None
    return round(t * 1e9)


def schema_kind(key: str) -> str | None:
    """The message kind of ``key`` (a key of SCHEMAS) if it is ``hil/<rig>/<kind>``, else None."""
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == "hil" and parts[1] and parts[2] in SCHEMAS:
        return parts[2]
    return None


def alive_payload(alive: bool) -> bytes:
    """The payload recorded for a liveliness token appearing (True) or disappearing (False)."""
    return b'{"alive": true}' if alive else b'{"alive": false}'


def strict_json(payload: bytes) -> tuple[Any, bytes | None, bool]:
    """(the decoded value, payload as strict JSON or None if it is not JSON, whether it had to be
    repaired).

    Python's json writes NaN/Infinity, which JSON.parse (Foxglove) rejects; those become null.
    """
    repaired = False

    def constant(_name: str) -> None:
        nonlocal repaired
        repaired = True

    try:
        value = json.loads(payload, parse_constant=constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None, None, False
    if repaired:
        return value, json.dumps(value, separators=(",", ":")).encode(), True
    return value, payload, False
