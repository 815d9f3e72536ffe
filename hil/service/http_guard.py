"""The API's HTTP server with errors that leak nothing (docs/security.md).

aiohttp answers a request it cannot parse with an error page that quotes the offending bytes and
logs the same bytes with a traceback: a header line such as ``Authorization: Bearer <token>\\x00``
puts the token into the log and echoes it back. :class:`GuardedAppRunner` serves the application
with a request handler whose error page is the status line only and whose log line names the peer,
the status and the kind of error, at most once per :data:`BAD_REQUEST_LOG_EVERY_S` (the rest are
counted into the next line).
"""

from __future__ import annotations

import asyncio
import logging
import time
from http import HTTPStatus
from typing import Any

from aiohttp import web
from aiohttp.web_protocol import RequestHandler
from aiohttp.web_server import Server

log = logging.getLogger("hil.service.api")

BAD_REQUEST_LOG_EVERY_S = 10.0
"""At most one log line about unparsable requests per this many seconds."""


class _ThrottledLog:
    """Warnings at most once per :data:`BAD_REQUEST_LOG_EVERY_S`; the ones left out are counted
    into the next line, so a flood cannot fill the log and is still seen.

    Args:
        now: the clock, s (injected in tests).
    """

    def __init__(self, now: Any = time.monotonic) -> None:
        self._now = now
        self._last_s = -float("inf")
        self._suppressed = 0

    def warn(self, message: str, *args: Any) -> None:
        now = self._now()
        if now - self._last_s < BAD_REQUEST_LOG_EVERY_S:
            self._suppressed += 1
            return
        more = f" (and {self._suppressed} more since the last line)" if self._suppressed else ""
        self._last_s, self._suppressed = now, 0
        log.warning(message + "%s", *args, more)


class _BadRequestLog(_ThrottledLog):
    """Content-free log lines about requests aiohttp could not handle."""

    def note(self, remote: str | None, status: int, exc: BaseException | None) -> None:
        kind = type(exc).__name__ if exc is not None else "error"
        self.warn("api: %s answered %d (%s)", remote or "a peer", status, kind)


BAD_REQUESTS = _BadRequestLog()


MAX_CONNECTIONS = 256
"""Open API connections at most (the unit's LimitNOFILE is 4096: descriptors stay for the rest)."""
HEADER_TIMEOUT_S = 10.0
"""A connection that has not sent one complete request header by then is closed, s."""
KEEPALIVE_TIMEOUT_S = 15.0
"""An idle keep-alive connection is closed after this, s (aiohttp's default is an hour)."""


class _ConnectionLog(_ThrottledLog):
    """Counts evicted and refused connections; says so in a throttled log line."""

    def __init__(self) -> None:
        super().__init__()
        self.evicted = 0
        self.refused = 0

    def note(self) -> None:
        self.warn(
            "api: at the %d-connection cap: %d idle connections closed, %d refused so far",
            MAX_CONNECTIONS, self.evicted, self.refused,
        )  # fmt: skip


CONNECTIONS = _ConnectionLog()


class _RedactingHandler(RequestHandler):
    """aiohttp's request handler with an error path that quotes nothing the peer sent, a cap on
    open connections and a deadline for the first request's header (slow-header floods).

    At the cap a new connection takes the place of the oldest one that has not sent a complete
    request yet, so idle connections cannot lock ``/health`` out; only when every open connection
    is busy with requests is the new one refused.
    """

    _header_deadline: Any = None

    def connection_made(self, transport: Any) -> None:
        manager = self._manager
        if manager is not None and len(manager._connections) >= MAX_CONNECTIONS:
            idle = next((h for h in manager._connections if h._request_count == 0), None)
            if idle is not None:
                idle.force_close()
                manager._connections.pop(idle, None)
                CONNECTIONS.evicted += 1
            else:
                CONNECTIONS.refused += 1
                CONNECTIONS.note()
                self._manager = None  # never registered: connection_lost has nothing to undo
                transport.abort()
                return
            CONNECTIONS.note()
        super().connection_made(transport)
        self._header_deadline = self._loop.call_later(HEADER_TIMEOUT_S, self._header_timeout)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self._request_count and self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _header_timeout(self) -> None:
        self._header_deadline = None
        if self._request_count == 0:
            self.force_close()

    def connection_lost(self, exc: BaseException | None) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None
        super().connection_lost(exc)

    def handle_error(
        self,
        request: Any,
        status: int = 500,
        exc: BaseException | None = None,
        message: str | None = None,
    ) -> web.StreamResponse:
        BAD_REQUESTS.note(getattr(request, "remote", None), status, exc)
        if request.writer.output_size > 0:  # as aiohttp: part of a response went out already
            raise ConnectionError("response already started; cannot send the error page")
        try:
            phrase = HTTPStatus(status).phrase
        except ValueError:
            phrase = "Error"
        resp = web.Response(status=status, text=f"{status} {phrase}\n", content_type="text/plain")
        resp.force_close()
        return resp


class _RedactingServer(Server):
    def __call__(self) -> RequestHandler:
        return _RedactingHandler(self, loop=self._loop, **self._kwargs)


class GuardedAppRunner(web.AppRunner):
    """``web.AppRunner`` whose connections use :class:`_RedactingHandler` (and a short keep-alive)."""

    def __init__(self, app: web.Application, **kwargs: Any) -> None:
        kwargs.setdefault("keepalive_timeout", KEEPALIVE_TIMEOUT_S)
        super().__init__(app, **kwargs)

    async def _make_server(self) -> Server:
        server = await super()._make_server()
        server.__class__ = _RedactingServer  # same layout, one method more: a safe class swap
        return server


AUTH_FAILURES_PER_WINDOW = 10
"""Failed authentications one peer may make per :data:`AUTH_WINDOW_S` before it is answered 429."""
AUTH_WINDOW_S = 60.0
AUTH_PEERS_TRACKED = 4096
"""Peers remembered at most (the oldest window is forgotten first): the table cannot grow without bound."""


class AuthThrottle:
    """Failed bearer-token attempts per peer: after :data:`AUTH_FAILURES_PER_WINDOW` in a window
    the peer is refused without the token being checked until the window ends; every failure is
    logged, at most once per :data:`BAD_REQUEST_LOG_EVERY_S`, without the token.

    Args:
        now: the clock, s (injected so that tests need no sleeps).
    """

    def __init__(self, now: Any = time.monotonic) -> None:
        self._now = now
        self._failures: dict[str, tuple[float, int]] = {}  # peer -> (window start s, failures)
        self._log = _ThrottledLog(now)

    def blocked(self, peer: str | None) -> bool:
        """True while ``peer`` has used up its failures in the current window."""
        entry = self._failures.get(peer or "?")
        if entry is None:
            return False
        start, count = entry
        if self._now() - start >= AUTH_WINDOW_S:
            del self._failures[peer or "?"]
            return False
        return count >= AUTH_FAILURES_PER_WINDOW

    def failed(self, peer: str | None, why: str) -> None:
        key = peer or "?"
        now = self._now()
        start, count = self._failures.get(key, (now, 0))
        if now - start >= AUTH_WINDOW_S:
            start, count = now, 0
        self._failures[key] = (start, count + 1)
        if len(self._failures) > AUTH_PEERS_TRACKED:
            del self._failures[next(iter(self._failures))]
        self._log.warn("api: failed authentication from %s: %s", key, why)


READS_PER_S_PER_PEER = 20.0
"""Sustained unauthenticated reads one peer may make per second (the dashboard needs ~1)."""
READ_BURST_PER_PEER = 40.0
UNLIMITED_PATHS = frozenset({"/ws", "/health"})
"""Reads never limited: the dashboard's WebSocket (one long connection) and /health, which costs a
few microseconds and must answer a supervisor during a flood."""
READ_TARPIT_S = 1.0
"""A read over the limits is answered 429 after this pause, s."""
READS_PER_S_TOTAL = 100.0
"""Sustained reads of all peers together per second: the handlers' work for reads is bounded
whoever asks (the loop shares the interpreter with this server)."""


class _Bucket:
    __slots__ = ("level", "stamp")

    def __init__(self, level: float, stamp: float) -> None:
        self.level = level
        self.stamp = stamp

    def take(self, now: float, rate: float, burst: float) -> bool:
        self.level = min(burst, self.level + (now - self.stamp) * rate)
        self.stamp = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


class ReadLimiter:
    """Token buckets for unauthenticated reads: per peer and in total (at most
    :data:`AUTH_PEERS_TRACKED` peers remembered).

    Args:
        now: the clock, s (injected in tests).
    """

    def __init__(self, now: Any = time.monotonic) -> None:
        self._now = now
        self._peers: dict[str, _Bucket] = {}
        self._total = _Bucket(2 * READS_PER_S_TOTAL, now())

    def allow(self, peer: str | None) -> bool:
        now = self._now()
        key = peer or "?"
        bucket = self._peers.get(key)
        if bucket is None:
            if len(self._peers) >= AUTH_PEERS_TRACKED:
                del self._peers[next(iter(self._peers))]
            bucket = self._peers[key] = _Bucket(READ_BURST_PER_PEER, now)
        return bucket.take(now, READS_PER_S_PER_PEER, READ_BURST_PER_PEER) and self._total.take(
            now, READS_PER_S_TOTAL, 2 * READS_PER_S_TOTAL
        )


def read_limit_middleware(limiter: ReadLimiter) -> Any:
    """aiohttp middleware: GET and HEAD requests (not :data:`UNLIMITED_PATHS`) beyond the
    limiter's rates are answered 429 after :data:`READ_TARPIT_S`, before any handler runs; POSTs
    (commands, which authenticate) pass."""

    @web.middleware
    async def limit(request: web.Request, handler: Any) -> web.StreamResponse:
        if (
            request.method in ("GET", "HEAD")
            and request.path not in UNLIMITED_PATHS
            and not limiter.allow(request.remote)
        ):
            # Answered after a pause that costs the server nothing (the connection just waits):
            # a flooding client is slowed to its connection count per second instead of being
            # served refusals as fast as it can ask for them.
            await asyncio.sleep(READ_TARPIT_S)
            return web.Response(status=429, text="429 Too Many Requests\n", headers={"Retry-After": "1"})
        return await handler(request)

    return limit
