"""The live web dashboard: a static page and a WebSocket that streams the loop's recent ticks.

:func:`add_routes` puts three routes on an :class:`aiohttp.web.Application` (the HTTP API of
:mod:`hil.service.api` calls it from its app factory):

- ``GET /``: the page (``static/index.html``);
- ``GET /static/{name}``: ``dashboard.js`` and ``dashboard.css`` (and the page again), nothing else;
- ``GET /static/vendor/{name}``: the vendored chart library, uPlot (``uPlot.iife.min.js``,
  ``uPlot.min.css``; MIT, see ``static/vendor/README.md``);
- ``GET /ws``: a WebSocket. The server sends one ``hello`` message, then an ``update`` about every
  :data:`UPDATE_INTERVAL_S` (see :func:`hello_message` and :class:`UpdateCursor` for the fields).
  Messages from the client are read (so a close is noticed) and ignored.

The session runs its loop in another thread. This module only *reads* the attributes the dashboard's
spec lists (mode, progress counters, learning, the :class:`~hil.core.control.LiveFeed`, the rig's
identity and sensor names) and never calls into the loop, so a slow or hostile browser cannot
delay a tick: the worst it can do is cost this server's thread some CPU.

The page is plain HTML/CSS/JS; its charts (zoom, cursor, legend) are uPlot's, vendored beside it
(no CDN), so it works on a rig's network without Internet access and ships inside the wheel as
package data. Each handler carries its OpenAPI operation (:func:`hil.service.openapi.documented`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import math
import re
import urllib.parse
from importlib import resources
from typing import TYPE_CHECKING, Any

from aiohttp import WSCloseCode, WSMsgType, web

from hil.service.openapi import documented, header, text_answer

if TYPE_CHECKING:
    from hil.core.control import LiveFeed
    from hil.core.session import Session

__all__ = [
    "PAGE_FILES",
    "STATIC_FILES",
    "UPDATE_INTERVAL_S",
    "VENDOR_FILES",
    "WS_OPERATION",
    "UpdateCursor",
    "add_routes",
    "hello_message",
]

log = logging.getLogger(__name__)

UPDATE_INTERVAL_S = 0.1
"""Time between two ``update`` messages on one WebSocket, s (the loop ticks at 20 Hz: ~2 ticks each)."""
TICKS_PER_MESSAGE = 500
"""At most this many ticks in one message (the newest): a lockstep run ticks thousands of times a
second and a browser only plots the last seconds anyway."""
WS_CLOSE_TIMEOUT_S = 1.0
"""How long a server-side close waits for the browser's close reply (aiohttp's default is 10 s,
which would hold up a daemon's shutdown behind one unresponsive tab)."""
WS_HEARTBEAT_S = 15.0
"""Ping interval: a browser that vanished without a close (laptop lid shut) is dropped after this."""

PAGE_FILES: dict[str, str] = {
    "index.html": "text/html",
    "dashboard.js": "text/javascript",
    "dashboard.css": "text/css",
}
"""``GET /static/{name}``: the page's own files, with their content types."""
VENDOR_FILES: dict[str, str] = {
    "uPlot.iife.min.js": "text/javascript",
    "uPlot.min.css": "text/css",
}
"""``GET /static/vendor/{name}``: the vendored chart library (``static/vendor/``)."""
STATIC_FILES: dict[str, str] = {**PAGE_FILES, **{f"vendor/{n}": t for n, t in VENDOR_FILES.items()}}
"""The only files served (paths under ``static/``), with their content types: a fixed table, so no
path from a request ever reaches the file system (no traversal, no directory listing)."""

# Same-origin everything: the page loads only its own script and style and talks only to this
# server (CSP 'self' covers ws:// to the same host). It also keeps a token typed into the page
# from being sent anywhere else by injected markup.
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)

_SOCKETS: web.AppKey[set[web.WebSocketResponse]] = web.AppKey("hil_dashboard_websockets", set)


# -- messages ------------------------------------------------------------------------------------
def _num(value: Any) -> float | None:
    """A float for JSON: NaN and infinities become null (``JSON.parse`` rejects ``NaN``)."""
    v = float(value)
    return v if math.isfinite(v) else None


def _sensor_names(session: Session) -> list[str]:
    feed = session.feed
    if feed is not None and feed.sensor_names:
        return list(feed.sensor_names)
    return [c.name for c in session.rig.backend.spec.sensors]


def _identity(session: Session) -> dict[str, Any]:
    cfg = session.rig.config
    return {"rig": cfg.rig.id, "kind": cfg.rig.kind, "sensor_names": _sensor_names(session)}


def hello_message(session: Session) -> dict[str, Any]:
    """The first message on a new WebSocket.

    ``{"type": "hello", "rig", "kind", "sensor_names", "sensor_units", "period_s"}``: what the page
    needs to label its plots. A client resets its buffers on ``hello`` (a reconnect starts afresh).
    """
    units = {c.name: c.unit for c in session.rig.backend.spec.sensors}
    names = _sensor_names(session)
    return {
        "type": "hello",
        **_identity(session),
        "sensor_units": [units.get(n, "") for n in names],
        "period_s": float(session.loop.period_s),
    }


def _tick_object(row: tuple[Any, ...]) -> dict[str, Any]:
    """One :class:`~hil.core.control.LiveFeed` row as a JSON object (field names of ``LiveFeed.FIELDS``)."""
    seq, t, tick, obs, filtered, command, reward, mode = row
    return {
        "seq": int(seq),
        "t": _num(t),
        "tick": int(tick),
        "obs": [_num(v) for v in obs],
        "filtered": [_num(v) for v in filtered],
        "command": _num(command),
        "reward": _num(reward),
        "mode": mode,
    }


class UpdateCursor:
    """What one WebSocket has been sent so far, and the next ``update`` message.

    ``update`` fields: ``ticks`` (feed rows newer than the last one sent, as objects with seq, t,
    tick, obs, filtered, command, reward, mode), ``mode``, ``learning``, ``failures``,
    ``longest_run_ticks``, ``ticks_total`` (progress.ticks), ``run_ticks``, ``session_ticks``,
    ``episodes`` (ticks per episode: the whole feed deque the first time, then only new ones),
    ``episodes_total`` (how many episodes this client has been sent in all), ``sensor_names``,
    ``rig``, ``kind``.
    """

    def __init__(self) -> None:
        self.seq = 0
        self.first = True
        self._episodes_total = 0  # feed.episodes_total at the last message
        self.episodes_sent = 0

    def _new_episodes(self, feed: LiveFeed) -> list[int]:
        """Episode lengths appended to the feed since the last message (``feed.episodes_total``
        counts every append, also those the full deque has dropped since)."""
        for _ in range(10):  # the loop may append between the reads: retry until they agree
            total = feed.episodes_total
            snapshot = list(feed.episodes)  # a copy: the loop may append meanwhile
            if feed.episodes_total == total:
                break
        if self.first:
            new = snapshot
        else:
            d = total - self._episodes_total
            new = snapshot[len(snapshot) - min(max(d, 0), len(snapshot)) :]
        self._episodes_total = total
        self.episodes_sent += len(new)
        return [int(v) for v in new]

    def update(self, session: Session) -> dict[str, Any]:
        """The next ``update`` message; advances the cursor."""
        progress = session.progress  # one read: a resume replaces the object
        failures = progress.failures
        feed = session.feed
        ticks: list[dict[str, Any]] = []
        episodes: list[int] = []
        if feed is not None:
            if feed.seq != self.seq:  # skip the deque copy when nothing is new
                rows = feed.since(self.seq, limit=TICKS_PER_MESSAGE)
                if rows:
                    self.seq = rows[-1][0]
                    ticks = [_tick_object(row) for row in rows]
            episodes = self._new_episodes(feed)
        self.first = False
        return {
            "type": "update",
            "ticks": ticks,
            "mode": session.mode,
            "learning": bool(session.learning),
            "failures": failures,
            "longest_run_ticks": progress.longest_run_ticks,
            "ticks_total": progress.ticks,
            "run_ticks": progress.run_ticks,
            "session_ticks": session.session_ticks,
            "episodes": episodes,
            "episodes_total": self.episodes_sent,
            **_identity(session),
        }


def _dumps(message: dict[str, Any]) -> str:
    # allow_nan=False: any non-finite float that slipped past _num is a bug, not a silent "NaN"
    # that breaks JSON.parse in every browser.
    return json.dumps(message, allow_nan=False, separators=(",", ":"))


# -- the routes' OpenAPI operations ---------------------------------------------------------------
def _file_operation(summary: str, names: dict[str, str] | None) -> dict[str, Any]:
    """The operation of a file route: 200 with one of its content types, 404 for other names."""
    table = names if names is not None else {"index.html": "text/html"}
    op: dict[str, Any] = {
        "summary": summary,
        "responses": {"200": text_answer("the file", sorted(set(table.values())))},
    }
    if names is not None:
        op["parameters"] = [
            {
                "name": "name",
                "in": "path",
                "required": True,
                "description": "one of the names listed: nothing else is served",
                "schema": {"type": "string", "enum": list(names)},
            }
        ]
        op["responses"]["404"] = text_answer("no such file")
    return op


def _ci(word: str) -> str:
    """A case-insensitive regular expression for ``word`` (without inline flags, which ECMA 262,
    the dialect of OpenAPI's ``pattern``, does not have)."""
    return "".join(f"[{c.upper()}{c.lower()}]" if c.isalpha() else re.escape(c) for c in word)


def _ws_header(name: str, description: str, schema: dict[str, Any]) -> dict[str, Any]:
    return {"name": name, "in": "header", "required": True, "description": description, "schema": schema}


WS_OPERATION: dict[str, Any] = {
    "summary": "WebSocket of live updates (the dashboard's feed)",
    "description": f"A WebSocket (RFC 6455): the server sends one hello message (rig, kind, sensor "
    f"names and units, period_s), then an update about every {UPDATE_INTERVAL_S * 1000:g} ms (ticks "
    "since the last one, mode, counters, new episodes); messages from the client are ignored. The "
    "upgrade is refused (403) unless Host is an IP literal, localhost or an [api] allowed_hosts name, "
    "and a browser's Origin is that same host (cross-site WebSocket hijacking, DNS rebinding). A "
    "request that is not a WebSocket handshake, such as a plain GET, is answered 400. Never "
    "read-limited.",
    "parameters": [
        _ws_header("Upgrade", "websocket", {"type": "string", "pattern": f"^ *{_ci('websocket')} *$"}),
        _ws_header(
            "Connection",
            "a comma-separated list with the token upgrade",
            {"type": "string", "pattern": f"^(.*,)?[ \\t]*{_ci('upgrade')}[ \\t]*(,.*)?$"},
        ),
        _ws_header(
            "Sec-WebSocket-Key",
            "16 random bytes in base64",
            {"type": "string", "pattern": "^[A-Za-z0-9+/]{21}[AQgw]==$"},
        ),
        _ws_header(
            "Sec-WebSocket-Version",
            "13 (RFC 6455; the drafts' 8 and 7 are accepted too)",
            {"type": "string", "enum": ["13", "8", "7"]},
        ),
    ],
    "responses": {
        "101": {
            "description": "Switching Protocols: the connection is a WebSocket from here on",
            "headers": {
                "Upgrade": header("websocket"),
                "Connection": header("upgrade"),
                "Sec-WebSocket-Accept": header("the handshake's answer to Sec-WebSocket-Key"),
            },
        },
        "400": text_answer("not a WebSocket handshake (a plain GET, a missing or bad upgrade header)"),
        "403": text_answer("Host or Origin refused: the reason as text"),
    },
}
"""``GET /ws`` in the OpenAPI document."""


# -- routes --------------------------------------------------------------------------------------
def _load_static() -> dict[str, bytes]:
    """Read the static files once, so a wheel built without them fails at start-up, not on a click."""
    folder = resources.files(__name__).joinpath("static")
    files: dict[str, bytes] = {}
    for name in STATIC_FILES:
        try:
            files[name] = folder.joinpath(name).read_bytes()
        except FileNotFoundError as exc:
            raise FileNotFoundError(
                f"hil.service.dashboard: static/{name} is missing "
                "(is 'dashboard/static/*' in the package data?)"
            ) from exc
    return files


async def _send_updates(ws: web.WebSocketResponse, session: Session) -> None:
    """Send an update every :data:`UPDATE_INTERVAL_S` until the socket closes."""
    cursor = UpdateCursor()
    try:
        while not ws.closed:
            await ws.send_str(_dumps(cursor.update(session)))
            await asyncio.sleep(UPDATE_INTERVAL_S)
    except ConnectionError:
        pass  # the browser went away mid-send; the reader side notices and ends the handler
    except Exception:
        # A bug here must not leave a socket open that silently stops updating: the page shows
        # "disconnected" and reconnects, and the log says why.
        log.exception("dashboard: update stream failed")
        await ws.close(code=WSCloseCode.INTERNAL_ERROR, message=b"update failed")


def _hostname(host: str) -> str:
    """``example.org:8080`` -> ``example.org``; ``[::1]:8080`` -> ``::1`` (lower case)."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def ws_refusal(host: str | None, origin: str | None, allowed: set[str]) -> str | None:
    """Why a WebSocket upgrade with these ``Host`` and ``Origin`` headers is refused, or None."""
    if not host:
        return "no Host header"
    name = _hostname(host)
    try:
        ipaddress.ip_address(name)
        literal = True
    except ValueError:
        literal = False
    if not (literal or name == "localhost" or name in allowed):
        return "Host is not this rig's address (add the name to [api] allowed_hosts)"
    if origin is not None:
        parts = urllib.parse.urlsplit(origin.strip())
        if parts.scheme not in ("http", "https") or parts.netloc.lower() != host.strip().lower():
            return "cross-origin WebSocket refused"
    return None


def add_routes(app: web.Application, session: Session) -> None:
    """Register ``GET /``, ``GET /static/{name}``, ``GET /static/vendor/{name}`` and ``GET /ws`` on
    ``app`` for ``session`` (and HEAD for the files).

    Also registers an ``on_shutdown`` handler that closes open WebSockets (code 1001), so the
    app's runner is not held up waiting for dashboard connections when the daemon stops.

    Raises:
        FileNotFoundError: if the static files are not installed next to this module.
    """
    files = _load_static()
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    page_headers = {**headers, "Content-Security-Policy": _CSP, "Referrer-Policy": "no-referrer"}

    def _file(name: str) -> web.Response:
        return web.Response(
            body=files[name],
            content_type=STATIC_FILES[name],
            charset="utf-8",
            headers=page_headers if name == "index.html" else headers,
        )

    @documented(_file_operation("The live dashboard page (HTML)", None))
    async def index(request: web.Request) -> web.Response:
        """The live dashboard page (HTML)."""
        return _file("index.html")

    @documented(_file_operation("The dashboard's script, style sheet or page", PAGE_FILES))
    async def static(request: web.Request) -> web.Response:
        """The dashboard's script, style sheet or page (name: dashboard.js, dashboard.css, index.html)."""
        name = request.match_info["name"]
        if name not in PAGE_FILES:
            raise web.HTTPNotFound(text=f"no static file {name!r}")
        return _file(name)

    @documented(_file_operation("The vendored chart library, uPlot (MIT)", VENDOR_FILES))
    async def vendor(request: web.Request) -> web.Response:
        """The vendored chart library, uPlot (name: uPlot.iife.min.js, uPlot.min.css)."""
        name = request.match_info["name"]
        if name not in VENDOR_FILES:
            raise web.HTTPNotFound(text=f"no vendored file {name!r}")
        return _file(f"vendor/{name}")

    allowed = {h.lower() for h in getattr(getattr(session.rig.config, "api", None), "allowed_hosts", ())}

    @documented(WS_OPERATION)
    async def websocket(request: web.Request) -> web.WebSocketResponse:
        """WebSocket of live updates: a hello message, then an update about every 100 ms. Refused
        (403) unless ``Host`` is an IP literal, ``localhost`` or an ``[api] allowed_hosts`` name and
        a browser's ``Origin`` is that same host (cross-site WebSocket hijacking, DNS rebinding)."""
        refusal = ws_refusal(request.headers.get("Host"), request.headers.get("Origin"), allowed)
        if refusal is not None:
            raise web.HTTPForbidden(text=refusal)
        ws = web.WebSocketResponse(timeout=WS_CLOSE_TIMEOUT_S, heartbeat=WS_HEARTBEAT_S)
        await ws.prepare(request)
        sockets = request.app[_SOCKETS]
        sockets.add(ws)
        sender: asyncio.Task[None] | None = None
        try:
            await ws.send_str(_dumps(hello_message(session)))
            sender = asyncio.create_task(_send_updates(ws, session))
            # Reading is how a close (or a dead connection) is noticed; the content is ignored.
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break
        except ConnectionError:
            pass  # gone before the hello went out
        finally:
            sockets.discard(ws)
            if sender is not None:
                sender.cancel()
                # Wait for it to finish so no task outlives the handler; its CancelledError is
                # collected here, while a cancellation of this handler still propagates.
                await asyncio.gather(sender, return_exceptions=True)
            await ws.close()
        return ws

    async def close_websockets(app: web.Application) -> None:
        open_sockets = app[_SOCKETS]  # apart: inside list(), mypy would infer the key from its context
        sockets = list(open_sockets)
        await asyncio.gather(
            *(ws.close(code=WSCloseCode.GOING_AWAY, message=b"server shutdown") for ws in sockets),
            return_exceptions=True,
        )

    if _SOCKETS not in app:  # add_routes twice on one app would fail on the routes anyway
        app[_SOCKETS] = set()
    app.on_shutdown.append(close_websockets)
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/static/vendor/{name}", vendor)
    # No implicit HEAD for /ws: a WebSocket has nothing to show a HEAD request.
    app.router.add_route("GET", "/ws", websocket)
