"""Writing TOML for the configs the experiments and benchmarks generate (Python 3.11 reads TOML
but does not write it): ``tomli-w``, the writer that pairs with the standard library's reader, with
the one refusal it lacks (a lone surrogate, which no TOML file can hold)."""

from __future__ import annotations

from typing import Any

import tomli_w


def _check_text(value: Any, where: str) -> None:
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise TypeError(f"{where}: a string with a lone surrogate cannot be written as TOML") from None
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_text(k, where)
            _check_text(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_text(v, f"{where}[{i}]")


def dump_toml(table: dict[str, Any]) -> str:
    """``table`` as TOML text (any nesting TOML allows: tables inside arrays of tables, keys that
    need quoting, control characters escaped).

    Raises:
        TypeError: for a value TOML cannot hold (None, an object, a lone surrogate).
    """
    _check_text(table, "")
    return tomli_w.dumps(table)


def toml_value(value: Any) -> str:
    """``value`` (bool, int, float incl. nan/inf, str, list or tuple of those) as one TOML value.

    Raises:
        TypeError: for a value TOML cannot hold.
    """
    if isinstance(value, list | tuple):  # inline, on one line (tomli-w spreads arrays over lines)
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict) or value is None:
        raise TypeError(f"cannot write {type(value).__name__} as one TOML value")
    return dump_toml({"v": value}).removeprefix("v = ").rstrip("\n")
