"""One cell of a benchmark's Markdown table (``hil bench`` and its sections share it)."""

from __future__ import annotations

from typing import Any


def cell(v: Any, *, digits: int = 1, plain_below: float = 1000.0) -> str:
    """``v`` as a table cell: "-" for None, floats with ``digits`` decimals below ``plain_below``
    and none from there on, numbers with thousands separators, anything else as ``str``."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.{digits}f}" if abs(v) < plain_below else f"{v:,.0f}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)
