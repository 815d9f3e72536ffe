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


def listen_problem(endpoint: str) -> str | None:
    """Why this process cannot listen on a Zenoh ``endpoint`` (``tcp/host:port``, ``tls/...``,
    ``udp/...``; options after ``#`` ignored), or None if it can or the locator is not one of
    those. Binds the address once and lets it go: a taken port or a foreign address is found at
    start, where it is one line, instead of inside Zenoh's background retries."""
    import socket

    proto, _, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if proto not in ("tcp", "tls", "udp", "quic") or not address:
        return None
    host, sep, port_text = address.rpartition(":")
    if not sep or not port_text.isdigit():
        return f"{endpoint!r} is not proto/host:port"
    host = host.strip("[]")
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    try:
        infos = socket.getaddrinfo(host, int(port_text), type=kind)
    except (OSError, UnicodeError) as exc:
        return f"cannot resolve {host!r}: {exc}"
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, kind) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(sockaddr)
        except OSError as exc:
            return f"cannot listen on {endpoint}: {exc.strerror or exc}"
    return None
