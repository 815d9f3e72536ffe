"""Writing TOML: the rig-config subset (tables, arrays of tables, scalars, lists), for the configs
the experiments and benchmarks generate (Python 3.11 reads TOML but does not write it)."""

from __future__ import annotations

import json
import math
from typing import Any


def toml_value(value: Any) -> str:
    """``value`` (bool, int, float incl. nan/inf, str, list or tuple of those) as a TOML value.

    Raises:
        TypeError: for anything else.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string for the text we write
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def dump_toml(table: dict[str, Any], prefix: str = "") -> str:
    """``table`` as TOML text (tables, arrays of tables, scalars and lists: what rig configs use).

    Raises:
        TypeError: for a value TOML cannot hold here.
    """
    lines: list[str] = []
    plain = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
    if prefix and (plain or not table):
        lines.append(f"[{prefix}]")
    lines += [f"{k} = {toml_value(v)}" for k, v in plain.items()]
    for key, value in table.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            lines.append(dump_toml(value, name))
        elif _is_table_array(value):
            for item in value:
                lines.append(f"[[{name}]]")
                lines += [f"{k} = {toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)
