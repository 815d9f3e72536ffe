"""The Zenoh session of a command-line tool (``hil monitor``, ``hil record``): it connects, never listens."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any


def tool_session_config(connect: Sequence[str], mode: str = "peer", scout: bool = False) -> Any:
    """A ``zenoh.Config``: ``mode``, ``connect/endpoints``, no listening (a tool only reads; zenoh's
    peer default would listen on every interface), multicast scouting only if ``scout``.

    Raises:
        ValueError: ``mode`` is not peer or client, or an endpoint is malformed.
    """
    import zenoh

    if mode not in ("peer", "client"):
        raise ValueError(f"--mode must be peer or client, got {mode!r}")
    config = zenoh.Config()
    try:
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("listen/endpoints", "[]")
        config.insert_json5("scouting/multicast/enabled", "true" if scout else "false")
    except zenoh.ZError as exc:
        raise ValueError(f"bad Zenoh endpoint in {list(connect)}: {exc}") from exc
    return config
