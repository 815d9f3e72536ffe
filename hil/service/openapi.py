"""The OpenAPI 3.1 document of the daemon's HTTP server (served at ``GET /openapi.json``).

Every operation declares every answer the server gives it, whichever layer gives it: the handler
(200, 400, 404, 409, 503, ...), the bearer-token check (401, 403, and 429 once a peer failed too
often), aiohttp's body limit (413), the read limiter in front of every GET and HEAD outside
:data:`hil.service.http_guard.UNLIMITED_PATHS` (429 after a pause), and for ``GET /ws`` the
WebSocket handshake (101, or 400 for a plain GET). The API's routes are described by
:data:`hil.service.api.ENDPOINTS`; any other route of the application (the dashboard's) by the
operation its handler carries (:func:`documented`), so the document never omits a route.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any, TypeVar

from aiohttp import web

from hil.core.session import CONTROL_MODES
from hil.service.http_guard import READ_TARPIT_S, UNLIMITED_PATHS


@dataclass(frozen=True)
class BodyField:
    """One boolean key of a command's JSON body.

    Attributes:
        name: the JSON key.
        description: what it means (goes into the OpenAPI document).
        required: whether a body must carry it.
        default: the value when absent (optional keys only).
    """

    name: str
    description: str
    required: bool = False
    default: bool = True

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "boolean", "description": self.description}
        if not self.required:
            out["default"] = self.default
        return out


@dataclass(frozen=True)
class Endpoint:
    """One route of the API: how it is served and how it is documented.

    Attributes:
        method: HTTP method (upper case).
        path: the URL path.
        handler: the :class:`_Api` method serving it (command routes: ``command``, which makes
            one handler per route).
        summary: one line for the OpenAPI document.
        description: more words for the OpenAPI document.
        responses: status code -> OpenAPI response object.
        command: for command routes, the :data:`hil.core.control.COMMANDS` kind sent to the loop.
        body: for command routes, the boolean keys the JSON body may carry (the first one, if
            any, becomes the command's ``on``).
    """

    method: str
    path: str
    handler: str
    summary: str
    description: str
    responses: Mapping[str, Mapping[str, Any]]
    command: str | None = None
    body: tuple[BodyField, ...] = ()

    def body_schema(self) -> dict[str, Any]:
        """The JSON schema of the request body (an object of the documented booleans only)."""
        schema: dict[str, Any] = {
            "type": "object",
            "properties": {f.name: f.schema() for f in self.body},
            "additionalProperties": False,
        }
        required = [f.name for f in self.body if f.required]
        if required:
            schema["required"] = required
        return schema


OPERATION_ATTR = "openapi_operation"
"""The attribute of a handler function that holds its OpenAPI operation (see :func:`documented`)."""

H = TypeVar("H", bound=Callable[..., Any])


def documented(operation: Mapping[str, Any]) -> Callable[[H], H]:
    """Decorator: ``handler``'s OpenAPI operation object (summary, description, parameters,
    responses), used by :func:`openapi_document` for a route that is not in the API's table."""

    def mark(handler: H) -> H:
        setattr(handler, OPERATION_ATTR, dict(operation))
        return handler

    return mark


# -- response objects -----------------------------------------------------------------------------
def header(description: str, schema: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """An OpenAPI header object (a string unless ``schema`` says otherwise)."""
    return {"description": description, "schema": dict(schema or {"type": "string"})}


RETRY_AFTER = header("seconds to wait before asking again", {"type": "string", "pattern": "^[0-9]+$"})


def json_answer(
    description: str, schema_ref: str, headers: Mapping[str, Mapping[str, Any]] | None = None
) -> dict[str, Any]:
    """A response with a JSON body of the component schema ``schema_ref``."""
    out: dict[str, Any] = {
        "description": description,
        "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{schema_ref}"}}},
    }
    if headers:
        out["headers"] = {k: dict(v) for k, v in headers.items()}
    return out


def text_answer(
    description: str,
    media_types: Iterable[str] = ("text/plain",),
    headers: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """A response whose body is text of one of ``media_types`` (a status line, an error, a file)."""
    out: dict[str, Any] = {
        "description": description,
        "content": {m: {"schema": {"type": "string"}} for m in media_types},
    }
    if headers:
        out["headers"] = {k: dict(v) for k, v in headers.items()}
    return out


READ_LIMITED = text_answer(
    f"this peer (or all peers together) read faster than the API serves reads: answered after "
    f"{READ_TARPIT_S:g} s, try again after Retry-After",
    headers={"Retry-After": RETRY_AFTER},
)
"""The read limiter's answer, on every GET and HEAD outside ``UNLIMITED_PATHS``."""


def command_responses(done: str, timeout_s: float) -> dict[str, dict[str, Any]]:
    """Every answer of a command route: the loop's (200, 409, 503), the token check's (401, 403,
    429), the body's (400, 413)."""
    return {
        "200": json_answer(f"the loop applied it: {done}", "CommandResult"),
        "400": json_answer("the body is not a JSON object of the documented keys and types", "Error"),
        "401": json_answer(
            "no bearer token", "Error", {"WWW-Authenticate": header('the scheme: Bearer realm="hil"')}
        ),
        "403": json_answer("wrong token, or the daemon has no token configured", "Error"),
        "409": json_answer("the loop refused the command (its reason in error and reason)", "Refused"),
        "413": text_answer("the body is larger than 1 MiB (aiohttp's limit)"),
        "429": json_answer(
            "this peer failed to authenticate too often in the last minute: refused unchecked "
            "until the minute is over",
            "Error",
            {"Retry-After": RETRY_AFTER},
        ),
        "503": json_answer(
            f"the loop did not apply it within {timeout_s:g} s (stopped or stalled); it was "
            "withdrawn and will not be applied",
            "Error",
        ),
    }


# -- schemas --------------------------------------------------------------------------------------
_SUMMARY_US = {
    "type": "object",
    "description": "us; null while there are no samples",
    "properties": {k: {"type": ["number", "null"]} for k in ("p50", "p99", "max", "mean")},
    "required": ["p50", "p99", "max", "mean"],
}


_NUMBER_OR_NULL = {"type": ["number", "null"]}
_MODEL_CHANNEL = {
    "type": "object",
    "description": "one measured channel over the window: samples, the NIS mean and the bias (null "
    "without samples), the model_drift bounds for this many samples (null below 20), and the ticks "
    "that were no samples: gated outliers, predictions outside the model's region, missing readings",
    "properties": {
        "unit": {"type": "string"},
        "samples": {"type": "integer"},
        "nis_mean": _NUMBER_OR_NULL,
        "nis_bound": _NUMBER_OR_NULL,
        "bias": {**_NUMBER_OR_NULL, "description": "mean innovation, in the channel's unit"},
        "bias_sigma": {**_NUMBER_OR_NULL, "description": "mean innovation over its predicted sigma"},
        "bias_bound_sigma": _NUMBER_OR_NULL,
        "resynced": {"type": "integer"},
        "gated": {"type": "integer"},
        "outside": {"type": "integer"},
        "missing": {"type": "integer"},
        "drift": {"type": "boolean"},
    },
    "required": ["unit", "samples", "nis_mean", "nis_bound", "bias", "drift"],
}
_MODEL = {
    "type": ["object", "null"],
    "description": "the drift watch (docs/icd.md): does the filter's model still fit; null for a filter "
    "without a model",
    "properties": {
        "window_s": {"type": "number"},
        "window_ticks": {"type": "integer"},
        "false_alarm": {"type": "number"},
        "fits_level": {"type": "number"},
        "drift": {"type": "boolean", "description": "true while any channel's model does not fit"},
        "channels": {"type": "object", "additionalProperties": _MODEL_CHANNEL},
    },
    "required": ["window_s", "window_ticks", "drift", "channels"],
}


def _health(healthy: bool) -> dict[str, Any]:
    props: dict[str, Any] = {
        "healthy": {"type": "boolean", "const": healthy},
        "mode": {"type": "string", "enum": list(CONTROL_MODES)},
        "last_tick_age_s": {"type": ["number", "null"], "description": "null before the first tick"},
        "period_s": {"type": "number"},
    }
    required = ["healthy", "mode", "last_tick_age_s", "period_s"]
    if not healthy:
        props["reason"] = {"type": "string", "description": "why not healthy"}
        required.append("reason")
    return {"type": "object", "properties": props, "required": required, "additionalProperties": False}


SCHEMAS: dict[str, dict[str, Any]] = {
    "Error": {
        "type": "object",
        "properties": {"error": {"type": "string"}},
        "required": ["error"],
    },
    "CommandResult": {
        "type": "object",
        "description": "The loop's answer; further keys depend on the command (was_latched, learning, "
        "pressed, reason).",
        "properties": {
            "command": {"type": "string"},
            "ok": {"type": "boolean", "const": True},
            "tick": {"type": "integer", "description": "the tick at which it was applied"},
        },
        "required": ["command", "ok"],
    },
    "Refused": {
        "type": "object",
        "properties": {
            "error": {"type": "string"},
            "command": {"type": "string"},
            "ok": {"type": "boolean", "const": False},
            "reason": {"type": "string"},
            "tick": {"type": "integer"},
        },
        "required": ["error", "command", "ok"],
    },
    "Healthy": _health(True),
    "Unhealthy": _health(False),
    "Status": {
        "type": "object",
        "properties": {
            "rig": {"type": "string"},
            "kind": {"type": "string", "enum": ["beam", "gripper"]},
            "mode": {"type": "string", "enum": list(CONTROL_MODES)},
            "learning": {"type": "boolean"},
            "estopped": {"type": "boolean"},
            "ticks": {"type": "integer", "description": "learning ticks in total (across restarts)"},
            "session_ticks": {"type": "integer", "description": "ticks since this daemon started"},
            "failures": {"type": "integer"},
            "longest_run_ticks": {"type": "integer"},
            "run_ticks": {"type": "integer"},
            "uptime_s": {"type": "number", "description": "since the API was built (daemon start), s"},
            "period_s": {"type": "number"},
            "lateness_us": {"$ref": "#/components/schemas/SummaryUs"},
            "compute_us": {"$ref": "#/components/schemas/SummaryUs"},
            "overruns": {"type": "integer"},
            "trips": {"type": "object", "additionalProperties": {"type": "integer"}},
            "backend_stats": {"type": "object"},
            "config_digest": {"type": "string"},
            "model": _MODEL,
        },
        "required": [
            "rig",
            "kind",
            "mode",
            "learning",
            "estopped",
            "ticks",
            "session_ticks",
            "failures",
            "longest_run_ticks",
            "run_ticks",
            "uptime_s",
            "period_s",
            "lateness_us",
            "compute_us",
            "overruns",
            "trips",
            "backend_stats",
            "config_digest",
            "model",
        ],
    },
    "SummaryUs": _SUMMARY_US,
    "Config": {"type": "object", "required": ["rig"], "properties": {"rig": {"type": "object"}}},
    "OpenApi": {
        "type": "object",
        "description": "an OpenAPI 3.1 document",
        "required": ["openapi", "info", "paths"],
        "properties": {"openapi": {"type": "string", "pattern": "^3\\.1\\."}},
    },
}


# -- the document ---------------------------------------------------------------------------------
SERVER_ANSWERS = (
    "Answers of the server itself, before any route: a path it does not have is 404, a method a "
    "path does not have is 405 (with Allow), a request it cannot parse as HTTP (a malformed or "
    "oversized header) is 400 with its status line only (text/plain, nothing of the request quoted)."
)
"""Said in ``info.description``: they are no operation's answers."""


def _resource_path(resource: web.AbstractResource) -> tuple[str, list[dict[str, Any]]]:
    """An aiohttp resource's OpenAPI path template and its path parameters."""
    info = resource.get_info()
    if "prefix" in info:  # a static directory
        return info["prefix"].rstrip("/") + "/{filename}", [
            {"name": "filename", "in": "path", "required": True, "schema": {"type": "string"}}
        ]
    if "formatter" in info:
        formatter: str = info["formatter"]
        names = [part.split("}")[0] for part in formatter.split("{")[1:]]
        params = [{"name": n, "in": "path", "required": True, "schema": {"type": "string"}} for n in names]
        return formatter, params
    return resource.canonical, []


def _operation_id(method: str, path: str) -> str:
    """``health_get``, ``static_name_get``, ``root_get``: unique per route, identifier-safe."""
    name = re.sub(r"[^A-Za-z0-9]+", "_", path).strip("_") or "root"
    return f"{name}_{method.lower()}"


def _version() -> str:
    try:
        return metadata.version("hil")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


def _read_limited(method: str, path: str) -> dict[str, dict[str, Any]]:
    """The read limiter's 429 when it stands in front of this route (see ``read_limit_middleware``)."""
    if method.upper() in ("GET", "HEAD") and path not in UNLIMITED_PATHS:
        return {"429": dict(READ_LIMITED)}
    return {}


def _router_operation(route: web.AbstractRoute, path: str, params: list[dict[str, Any]]) -> dict[str, Any]:
    """The operation of a route outside the API's table: its handler's :func:`documented`
    operation, else a summary from its docstring and a ``default`` response."""
    method = route.method.lower()
    given = getattr(route.handler, OPERATION_ATTR, None)
    if given is not None:
        op = {"operationId": _operation_id(method, path), "tags": ["dashboard"], **given}
        if method == "head":
            op["summary"] = f"{op.get('summary', path)} (headers only)"
    else:
        handler_doc = (getattr(route.handler, "__doc__", None) or "").strip()
        op = {
            "operationId": _operation_id(method, path),
            "summary": handler_doc.splitlines()[0] if handler_doc else f"{route.method} {path}",
            "tags": ["dashboard"],
            "responses": {"default": {"description": "served by hil.service.dashboard"}},
        }
        if params:
            op["parameters"] = params
    op["responses"] = {**op["responses"], **_read_limited(method, path)}
    return op


def openapi_document(
    app: web.Application, endpoints: Iterable[Endpoint], description: str = ""
) -> dict[str, Any]:
    """The OpenAPI 3.1 document for every route of ``app``.

    Args:
        app: the application, with its router complete (every route is documented).
        endpoints: the API's route table (:data:`hil.service.api.ENDPOINTS`).
        description: the document's ``info.description``.
    """
    paths: dict[str, dict[str, Any]] = {}
    for e in endpoints:
        op: dict[str, Any] = {
            "operationId": _operation_id(e.method, e.path),
            "summary": e.summary,
            "description": e.description,
            "tags": ["commands" if e.command else "monitoring"],
            "responses": {code: dict(r) for code, r in e.responses.items()} | _read_limited(e.method, e.path),
        }
        if e.command is not None:
            op["security"] = [{"bearerAuth": []}]
            op["requestBody"] = {
                "required": any(f.required for f in e.body),
                "content": {"application/json": {"schema": e.body_schema()}},
            }
        paths.setdefault(e.path, {})[e.method.lower()] = op
    for route in app.router.routes():
        resource = route.resource
        if resource is None or route.method == "*":
            continue
        path, params = _resource_path(resource)
        if route.method.lower() in paths.get(path, {}):
            continue
        paths.setdefault(path, {})[route.method.lower()] = _router_operation(route, path, params)
    return {
        "openapi": "3.1.0",
        "info": {
            "title": "hil daemon",
            "version": _version(),
            "description": f"{description}\n\n{SERVER_ANSWERS}" if description else SERVER_ANSWERS,
        },
        "paths": paths,
        "components": {
            "securitySchemes": {
                "bearerAuth": {
                    "type": "http",
                    "scheme": "bearer",
                    "description": "The token of the rig's token file ([telemetry] token_file).",
                }
            },
            "schemas": SCHEMAS,
        },
    }
