"""Values as JSON can carry them: the daemon's numbers leave as telemetry, HTTP replies and MCAP."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def jsonable(value: Any) -> Any:
    """NaN/inf -> None (JSON has none), numpy scalars/arrays -> Python, tuples and sets -> lists,
    mapping keys -> str; recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return jsonable(value.tolist())
    return value
