"""The daemon's HTTP API (aiohttp): health, status, Prometheus metrics, config and remote commands.

The web server runs in its own thread with its own asyncio loop (:class:`ApiServer`); the control
loop runs in another. The web side only *reads* the session's attributes (plain reads of counters
and the thread-safe histograms) and sends commands through ``session.inbox``, which the loop drains
at the start of a tick: nothing here can hold up a tick.

Routes (documented by the OpenAPI 3.1 document served at ``GET /openapi.json``):

=================  =======================================================================
GET /health        200 when the loop ticked within 3 periods and the mode is ``active``, else 503
GET /status        counters, loop timing summaries, safety trips, backend stats, config digest,
                   the drift watch's model fit
GET /metrics       Prometheus text exposition (OpenMetrics when the scraper asks for it)
GET /config        the effective config, secrets redacted
POST /estop        latch the e-stop                          (bearer token)
POST /clear        clear a latched e-stop or fault           (bearer token)
POST /learning     ``{"enabled": bool}``: learn, or freeze the weights (bearer token)
POST /crush        ``{"pressed": bool}``: the gripper's operator button (bearer token)
GET /openapi.json  this API's OpenAPI document
=================  =======================================================================

A command is answered 200 with the loop's result, 409 when the loop refused it, 503 when the loop
did not apply it within :data:`COMMAND_TIMEOUT_S`; 401 without a bearer token, 403 with a wrong
one (or when the daemon has no token at all), 400 for a body that is not a JSON object of the
documented booleans. The dashboard (:mod:`hil.service.dashboard`, when installed) adds ``GET /``,
``/static/*`` and ``GET /ws`` to the same application.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hmac
import json
import math
import threading
import time
from collections.abc import Awaitable, Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from aiohttp import web
from prometheus_client.exposition import choose_encoder

from hil.common.jsonsafe import jsonable
from hil.core.session import Session
from hil.service.http_guard import (
    AuthThrottle,
    GuardedAppRunner,
    ReadLimiter,
    read_limit_middleware,
)
from hil.service.metrics import OPENAPI_DESCRIPTION as _METRICS_DESCRIPTION
from hil.service.metrics import registry_for
from hil.service.metrics import snapshot as _snapshot
from hil.service.openapi import BodyField, Endpoint, command_responses, json_answer, text_answer
from hil.service.openapi import openapi_document as _openapi_document

COMMAND_TIMEOUT_S = 2.0
"""How long a command request waits for the loop to apply it before it is answered 503, s."""
HEALTHY_PERIODS = 3
"""The loop is healthy while its last tick ended less than this many periods ago."""
SECRET_PARTS = ("token", "key", "password", "secret")
"""A config key containing one of these (or ending in ``certificate``) is shown as :data:`REDACTED`."""
REDACTED = "***"
SHUTDOWN_TIMEOUT_S = 0.5
"""How long stopping the server waits for requests in flight before cancelling them, s."""
_WAIT_SLICE_S = 0.1  # a command wait blocks an executor thread this long at most: bounds stop()
_WAIT_THREADS = 8  # concurrent command waits; more requests queue (each still has its deadline)
_REALM = 'Bearer realm="hil"'

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


# -- the route table ------------------------------------------------------------------------------
_HEALTH_REASONS = (
    "the loop has not ticked yet, or not within the last periods (stalled or stopped); a checkpoint "
    "or e-stop marker could not be written; the mode is not active (inactive, fault, estop); the "
    "thread that answers remote commands is not running"
)

ENDPOINTS: tuple[Endpoint, ...] = (
    Endpoint(
        "GET",
        "/health",
        "health",
        "Liveness of the control loop",
        f"Healthy while the loop ticked within {HEALTHY_PERIODS} periods and the mode is active; "
        f"otherwise 503, by design (a supervisor's probe reads the status code): {_HEALTH_REASONS}. "
        "Never read-limited.",
        {
            "200": json_answer("the loop runs and controls the rig", "Healthy"),
            "503": json_answer("not healthy: reason says why", "Unhealthy"),
        },
    ),
    Endpoint(
        "GET",
        "/status",
        "status",
        "The daemon's state and counters",
        "Read from the running session on each request. Durations in us; NaN (no samples) is null.",
        {"200": json_answer("the status", "Status")},
    ),
    Endpoint(
        "GET",
        "/metrics",
        "metrics",
        "Prometheus metrics",
        _METRICS_DESCRIPTION,
        {"200": text_answer("the metrics", ("text/plain", "application/openmetrics-text"))},
    ),
    Endpoint(
        "GET",
        "/config",
        "config",
        "The effective rig configuration",
        f"Every section of the config file with defaults filled in. Values of keys containing "
        f"{', '.join(SECRET_PARTS)} or ending in certificate are shown as {REDACTED!r}; "
        "non-finite numbers as the strings inf, -inf, nan.",
        {"200": json_answer("the config", "Config")},
    ),
    Endpoint(
        "POST",
        "/estop",
        "command",
        "Latch the e-stop",
        "The safe command goes out from the next tick on until POST /clear. The body may be empty or {}.",
        command_responses("the e-stop is latched", COMMAND_TIMEOUT_S),
        command="estop",
    ),
    Endpoint(
        "POST",
        "/clear",
        "command",
        "Clear a latched e-stop or fault",
        "Control resumes at the next tick (result was_latched says whether one was). The body may be "
        "empty or {}.",
        command_responses("cleared", COMMAND_TIMEOUT_S),
        command="clear",
    ),
    Endpoint(
        "POST",
        "/learning",
        "command",
        "Turn learning on or off",
        "Off freezes the learner's weights; it still controls the rig.",
        command_responses("learning is as asked", COMMAND_TIMEOUT_S),
        command="learning",
        body=(BodyField("enabled", "true: learn; false: freeze the weights", required=True),),
    ),
    Endpoint(
        "POST",
        "/crush",
        "command",
        "Press or release the operator's crush button",
        "Gripper rigs with an operator button only: on any other backend the loop refuses (409). "
        "The body may be empty (pressed).",
        command_responses("the button is as asked", COMMAND_TIMEOUT_S),
        command="crush",
        body=(BodyField("pressed", "true: press; false: release", default=True),),
    ),
    Endpoint(
        "GET",
        "/openapi.json",
        "openapi",
        "This document",
        "OpenAPI 3.1 description of every route of the server.",
        {"200": json_answer("the document", "OpenApi")},
    ),
)


# -- helpers --------------------------------------------------------------------------------------


def _is_secret(key: str) -> bool:
    k = key.lower()
    return any(part in k for part in SECRET_PARTS) or k.endswith("certificate")


def redact(value: Any) -> Any:
    """A JSON-able copy of a config mapping with secrets replaced by :data:`REDACTED`.

    Applies to nested mappings and lists at any depth. Non-finite floats become ``"inf"``,
    ``"-inf"`` or ``"nan"`` (JSON has no such numbers, and null would hide what the config says).
    """
    if isinstance(value, Mapping):
        return {str(k): (REDACTED if _is_secret(str(k)) else redact(v)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [redact(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if hasattr(value, "tolist"):
        return redact(value.tolist())
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)  # paths and the like


def _error(status: int, message: str, headers: Mapping[str, str] | None = None) -> web.Response:
    return web.json_response({"error": message}, status=status, headers=headers)


def _parse_body(raw: bytes, endpoint: Endpoint) -> dict[str, bool] | str:
    """The body's values by key (defaults filled in), or the reason it is refused.

    An empty body means ``{}``. Anything else must be UTF-8 JSON: an object whose keys are the
    endpoint's fields, each a boolean.
    """
    if raw.strip():
        try:
            body = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            return "the body is not UTF-8"
        except (ValueError, RecursionError):  # RecursionError: absurdly deep nesting
            return "the body is not JSON"
    else:
        body = {}
    if not isinstance(body, dict):
        return "the body must be a JSON object"
    fields = {f.name: f for f in endpoint.body}
    unknown = sorted(set(body) - set(fields))
    if unknown:
        allowed = ", ".join(fields) or "none"
        return f"unknown key(s) {', '.join(map(repr, unknown))} (allowed: {allowed})"
    values: dict[str, bool] = {}
    for name, f in fields.items():
        if name not in body:
            if f.required:
                return f"missing {name!r} (true or false)"
            values[name] = f.default
        elif not isinstance(body[name], bool):
            return f"{name!r} must be true or false"
        else:
            values[name] = body[name]
    return values


# -- the application ------------------------------------------------------------------------------
class _Api:
    """The handlers, bound to one session and token."""

    def __init__(self, session: Session, token: str | None, command_timeout_s: float) -> None:
        self.session = session
        self.token = token
        self.command_timeout_s = command_timeout_s
        self.started_s = getattr(session, "started_s", time.monotonic())
        self.registry = registry_for(session)  # hil.service.metrics
        self.executor: ThreadPoolExecutor | None = None  # made at startup (threads only while serving)
        self.closing = False
        self.document: dict[str, Any] = {}  # the OpenAPI document, made at startup
        self.throttle = AuthThrottle()
        self.limits = True

    # -- life cycle (aiohttp signals) --
    async def on_startup(self, app: web.Application) -> None:
        self.executor = ThreadPoolExecutor(_WAIT_THREADS, thread_name_prefix="hil-api-wait")
        # The router is frozen now: the document covers every route, the dashboard's too.
        self.document = openapi_document(app)

    async def on_shutdown(self, app: web.Application) -> None:
        self.closing = True  # command waits end within one slice instead of their 2 s

    async def on_cleanup(self, app: web.Application) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)

    # -- GET --
    async def health(self, request: web.Request) -> web.Response:
        """200 while the loop ticked within :data:`HEALTHY_PERIODS` periods in mode active, else 503."""
        s = self.session
        period_s = s.loop.period_s
        last = s.last_tick_s
        age_s = time.monotonic() - last if math.isfinite(last) else None
        mode = s.mode
        reason = None
        if age_s is None:
            reason = "the loop has not ticked yet"
        elif age_s > HEALTHY_PERIODS * period_s:
            reason = (
                f"no tick for {age_s:.3f} s (more than {HEALTHY_PERIODS} periods of {period_s:g} s): "
                "the loop is stalled or stopped"
            )
        elif getattr(s, "persistence_errors", None):
            # Before the mode: an e-stop whose marker is not on disk must say so while e-stopped.
            reason = "; ".join(sorted(s.persistence_errors.values()))
        elif mode != "active":
            reason = f"the control mode is {mode!r}"
        elif s.telemetry is not None and not s.telemetry.commands_alive():
            reason = "the thread that answers remote commands is not running"
        body: dict[str, Any] = {
            "healthy": reason is None,
            "mode": mode,
            "last_tick_age_s": None if age_s is None else round(age_s, 6),
            "period_s": period_s,
        }
        if reason is not None:
            body["reason"] = reason
        return web.json_response(body, status=200 if reason is None else 503)

    async def status(self, request: web.Request) -> web.Response:
        """Counters, timing summaries (us), trips and identity, read from the session now."""
        s = self.session
        cfg = s.rig.config
        stats = s.loop.stats
        p = s.progress
        backend = s.rig.backend
        body = {
            "rig": cfg.rig.id,
            "kind": cfg.rig.kind,
            "mode": s.mode,
            "learning": s.learning,
            "estopped": s.rig.safety.estopped,
            "ticks": p.ticks,
            "session_ticks": s.session_ticks,
            "failures": p.failures,
            "longest_run_ticks": p.longest_run_ticks,
            "run_ticks": p.run_ticks,
            "uptime_s": round(time.monotonic() - self.started_s, 3),
            "period_s": s.loop.period_s,
            "lateness_us": stats.lateness.summary(),
            "compute_us": stats.compute.summary(),
            "overruns": stats.overruns,
            "trips": _snapshot(s.rig.safety.trips),
            "backend_stats": backend.stats() if hasattr(backend, "stats") else {},
            "config_digest": cfg.digest(),
            "model": s.rig.drift.stats() if s.rig.drift is not None else None,
        }
        return web.json_response(jsonable(body))

    async def metrics(self, request: web.Request) -> web.Response:
        """Prometheus text, or OpenMetrics when the ``Accept`` header asks for it."""
        encoder, content_type = choose_encoder(request.headers.get("Accept", ""))
        return web.Response(body=encoder(self.registry), headers={"Content-Type": content_type})

    async def config(self, request: web.Request) -> web.Response:
        """The effective config with secrets redacted (see :func:`redact`)."""
        return web.json_response(redact(dataclasses.asdict(self.session.rig.config)))

    async def openapi(self, request: web.Request) -> web.Response:
        """The OpenAPI document made at startup."""
        return web.json_response(self.document)

    # -- POST --
    def _refuse(self, request: web.Request) -> web.Response | None:
        """401/403 unless the request carries the bearer token."""
        if self.token is None:
            return _error(403, "no token configured: remote commands are disabled")
        peer = request.remote
        if self.limits and self.throttle.blocked(peer):
            return _error(429, "too many failed authentications: try again later", {"Retry-After": "60"})
        scheme, _, given = request.headers.get("Authorization", "").strip().partition(" ")
        given = given.strip()
        if scheme.lower() != "bearer" or not given:
            self.throttle.failed(peer, "no bearer token")
            return _error(
                401, "an Authorization: Bearer <token> header is required", {"WWW-Authenticate": _REALM}
            )
        # Bytes, not str: compare_digest refuses non-ASCII str, and a header may carry anything.
        if not hmac.compare_digest(given.encode("utf-8", "surrogateescape"), self.token.encode()):
            self.throttle.failed(peer, "wrong token")
            return _error(403, "wrong token")
        return None

    def command(self, endpoint: Endpoint) -> Handler:
        """The handler of a command route."""
        kind = endpoint.command
        assert kind is not None

        async def handle(request: web.Request) -> web.Response:
            return await self._command(request, endpoint, kind)

        handle.__doc__ = endpoint.summary
        return handle

    async def _command(self, request: web.Request, endpoint: Endpoint, kind: str) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused  # before reading the body: strangers' bodies are not parsed
        values = _parse_body(await request.read(), endpoint)
        if isinstance(values, str):
            return _error(400, values)
        on = next(iter(values.values()), True)
        cmd = self.session.inbox.submit(kind, on=on, source="http")
        result = await self._wait(cmd.wait)
        if result is None and not cmd.withdraw():
            result = await asyncio.get_running_loop().run_in_executor(self.executor, cmd.wait, 1.0)
        if result is None:
            why = "the API is stopping" if self.closing else "the loop is stopped or stalled"
            return _error(
                503,
                f"not applied within {self.command_timeout_s:g} s ({why}); it was withdrawn and will "
                "not be applied",
            )
        body = jsonable({"command": kind, **result})
        if not result.get("ok", False):
            return web.json_response({"error": str(result.get("reason", "refused")), **body}, status=409)
        return web.json_response(body)

    async def _wait(self, wait: Callable[[float], dict[str, Any] | None]) -> dict[str, Any] | None:
        """``wait(timeout_s)`` in the executor, in short slices until the command timeout.

        Slices, because a thread blocked in a wait cannot be interrupted: stopping the server
        would otherwise wait up to the whole timeout for it.
        """
        assert self.executor is not None
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + self.command_timeout_s
        while not self.closing:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            result = await loop.run_in_executor(self.executor, wait, min(_WAIT_SLICE_S, remaining))
            if result is not None:
                return result
        return None


API_KEY: web.AppKey[_Api] = web.AppKey("hil_api", _Api)


def build_app(
    session: Session,
    *,
    token: str | None,
    command_timeout_s: float = COMMAND_TIMEOUT_S,
    limits: bool = True,
) -> web.Application:
    """The API (and the dashboard, when :mod:`hil.service.dashboard` is installed) for a running session.

    Args:
        session: the session whose loop runs in another thread; read, and sent commands through
            its inbox.
        token: the bearer token POSTs must carry; None refuses every POST with 403.
        command_timeout_s: how long a command waits for the loop before a 503, s.
        limits: answer GETs beyond :class:`hil.service.http_guard.ReadLimiter`'s rates, and peers that
            failed to authenticate too often (:class:`hil.service.http_guard.AuthThrottle`), with 429 (off
            only for tests that send requests as fast as they can).

    Raises:
        ValueError: for a ``command_timeout_s`` that is not positive.
        ImportError: if :mod:`hil.service.dashboard` exists but fails to import (its absence is fine).
    """
    if not command_timeout_s > 0:
        raise ValueError(f"command_timeout_s must be > 0, got {command_timeout_s}")
    api = _Api(session, token, command_timeout_s)
    api.limits = limits
    middlewares = [read_limit_middleware(ReadLimiter())] if limits else []
    app = web.Application(middlewares=middlewares)
    app[API_KEY] = api
    for endpoint in ENDPOINTS:
        # add_route, not add_get: no implicit HEAD routes, so the router is exactly the table.
        handler = api.command(endpoint) if endpoint.command else getattr(api, endpoint.handler)
        app.router.add_route(endpoint.method, endpoint.path, handler)
    app.on_startup.append(api.on_startup)
    app.on_shutdown.append(api.on_shutdown)
    app.on_cleanup.append(api.on_cleanup)
    try:
        from hil.service.dashboard import add_routes
    except ModuleNotFoundError as exc:
        # Only the dashboard's absence is tolerated; a dashboard that fails to import is a bug.
        if exc.name != "hil.service.dashboard":
            raise
    else:
        add_routes(app, session)
    return app


# -- the OpenAPI document -------------------------------------------------------------------------
def openapi_document(app: web.Application) -> dict[str, Any]:
    """The OpenAPI 3.1 document for every route of ``app`` (see :mod:`hil.service.openapi`)."""
    return _openapi_document(app, ENDPOINTS, __doc__.split("\n\n")[0] if __doc__ else "")


# -- the server thread ----------------------------------------------------------------------------
class ApiServer:
    """Serves :func:`build_app` from its own thread and asyncio loop.

    Args:
        session: the running session (see :func:`build_app`).
        token: the bearer token for commands (None: commands refused).
        host: the address to listen on.
        port: the TCP port; 0 picks a free one (read :attr:`port` after :meth:`start`).
        command_timeout_s: see :func:`build_app`.

    Attributes:
        app: the application (its routes can be inspected before :meth:`start`).
        port: the bound port once started.
    """

    def __init__(
        self,
        session: Session,
        token: str | None,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        limits: bool = True,
    ) -> None:
        self.app = build_app(session, token=token, command_timeout_s=command_timeout_s, limits=limits)
        self.host = host
        self.port = port
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        """``http://host:port`` of the running server."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> None:
        """Start serving; returns once the socket listens.

        Raises:
            RuntimeError: if already started (an application is served once), or the server did
                not come up within ``timeout_s``.
            OSError: if the address cannot be bound (port in use, ...).
        """
        if self._thread is not None:
            raise RuntimeError("ApiServer.start: already started (a server is single-use)")
        self._thread = threading.Thread(target=self._run, name="hil-api", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise RuntimeError(f"the HTTP API did not start within {timeout_s:g} s")
        if self._error is not None:
            self._thread.join(timeout_s)
            raise self._error

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving: requests in flight get :data:`SHUTDOWN_TIMEOUT_S`, then the thread ends.

        Safe to call twice or before :meth:`start`.

        Raises:
            RuntimeError: if the server thread is still running after ``timeout_s``.
        """
        thread = self._thread
        if thread is None:
            return
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None and not loop.is_closed():
            # RuntimeError: the loop closed in the meantime, so the thread is ending anyway.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stopping.set)
        thread.join(timeout_s)
        if thread.is_alive():
            raise RuntimeError(f"the HTTP API thread did not stop within {timeout_s:g} s")

    def __enter__(self) -> ApiServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        # asyncio.run also shuts down the loop's default executor, so no thread outlives stop().
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        runner = GuardedAppRunner(self.app, handle_signals=False, shutdown_timeout=SHUTDOWN_TIMEOUT_S)
        try:
            await runner.setup()
            site = web.TCPSite(runner, self.host, self.port)
            await site.start()
            self.port = int(runner.addresses[0][1])
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            await runner.cleanup()
            return
        self._ready.set()
        try:
            await self._stopping.wait()
        finally:
            await runner.cleanup()
