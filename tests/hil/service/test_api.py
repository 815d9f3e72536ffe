"""The HTTP API (hil.service.api) against a real server on port 0 and a real session on the simulated beam.

Each test runs its own session (in a thread, real time at 20 Hz) and server, and stops both: the
conftest fixture fails a test that leaves threads behind. Nothing sleeps for a fixed time: tests
poll a condition with a bounded timeout.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.client
import json
import logging
import platform
import re
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import generate_latest
from prometheus_client.openmetrics.parser import text_string_to_metric_families as openmetrics_families
from prometheus_client.parser import text_string_to_metric_families

from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.control import LiveFeed
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session
from hil.service.api import ApiServer, build_app, openapi_document, redact
from hil.service.metrics import LATENCY_EDGES_US, registry_for

ROOT = Path(__file__).resolve().parents[3]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"
TOKEN = "test-token-0123456789"
COMMANDS = ("/estop", "/clear", "/learning", "/crush")
# What the spec asks for; the dashboard, once installed, adds routes of its own to the app.
API_ROUTES = {
    ("get", "/health"),
    ("get", "/status"),
    ("get", "/metrics"),
    ("get", "/config"),
    ("get", "/openapi.json"),
    *(("post", path) for path in COMMANDS),
}
# Generous upper bound: a test that hangs is stopped by its teardown long before this.
SESSION_DURATION_S = 120.0


# -- helpers --------------------------------------------------------------------------------------
def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = 5.0) -> None:
    """Poll ``condition`` until it holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def make_session(config: Path = BEAM_SIM) -> Session:
    cfg = load_config(config)
    clock = MonotonicClock()
    rig = build_rig(cfg, clock=clock, seed=0)
    options = RunOptions(seed=0, duration_s=SESSION_DURATION_S, checkpoints=False, resume=False)
    feed = LiveFeed(sensor_names=tuple(c.name for c in rig.backend.spec.sensors))
    return Session(rig, clock, options, feed=feed)


@contextmanager
def running(session: Session) -> Iterator[Session]:
    """Run ``session`` in a thread until the block ends; returns once it ticks in mode active."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            session.run()
        except BaseException as exc:  # reported by the test, not lost in the thread
            errors.append(exc)

    thread = threading.Thread(target=run, name="test-session")
    thread.start()
    try:
        wait_until(lambda: session.session_ticks > 0 and session.mode == "active", "the first tick")
        yield session
    finally:
        session.stop()
        thread.join(5.0)
    assert not thread.is_alive(), "the session did not stop"
    assert not errors, errors


@contextmanager
def serving(session: Session, token: str | None = TOKEN, **kwargs: Any) -> Iterator[ApiServer]:
    server = ApiServer(session, token, "127.0.0.1", 0, **kwargs)
    server.start()
    try:
        yield server
    finally:
        server.stop()


@dataclass
class Reply:
    status: int
    headers: http.client.HTTPMessage
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def call(
    server: ApiServer,
    method: str,
    path: str,
    body: bytes | dict[str, Any] | None = None,
    headers: dict[str, str] | None = None,
    token: str | None = None,
) -> Reply:
    """One request on a new connection; ``token`` adds the bearer header."""
    hdrs = dict(headers or {})
    if token is not None:
        hdrs["Authorization"] = f"Bearer {token}"
    data = json.dumps(body).encode() if isinstance(body, dict) else body
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10.0)
    try:
        conn.request(method, path, body=data, headers=hdrs)
        resp = conn.getresponse()
        return Reply(resp.status, resp.headers, resp.read())
    finally:
        conn.close()


@pytest.fixture
def live() -> Iterator[tuple[Session, ApiServer]]:
    """A running session on the simulated beam and a server for it."""
    with running(make_session()) as session, serving(session) as server:
        yield session, server


# -- a small JSON-schema checker for the responses (only the keywords the document uses) ----------
def resolve(schema: dict[str, Any], doc: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        ref = schema["$ref"]
        assert ref.startswith("#/"), ref
        node: Any = doc
        for part in ref[2:].split("/"):
            node = node[part]
        schema = node
    return schema


_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def check_schema(value: Any, schema: dict[str, Any], doc: dict[str, Any], where: str = "$") -> None:
    schema = resolve(schema, doc)
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_TYPES[t](value) for t in types), f"{where}: {value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"], f"{where}: {value!r} != {schema['const']!r}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing {key!r}"
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, v in value.items():
            if key in props:
                check_schema(v, props[key], doc, f"{where}.{key}")
            elif extra is False:
                pytest.fail(f"{where}: unexpected key {key!r}")
            elif isinstance(extra, dict):
                check_schema(v, extra, doc, f"{where}.{key}")


def check_documented(doc: dict[str, Any], method: str, path: str, reply: Reply) -> None:
    """The reply's status is documented for the operation, with its content type and headers, and
    a JSON body matches its schema."""
    op = doc["paths"][path][method.lower()]
    responses = op["responses"]
    key = str(reply.status)
    assert key in responses or "default" in responses, f"{method} {path}: {reply.status} undocumented"
    response = responses.get(key, responses.get("default", {}))
    if response.get("content") and reply.body:
        declared = response["content"]
        assert reply.headers.get_content_type() in declared, (method, path, reply.status, reply.headers)
    for name in response.get("headers", {}):
        assert name in reply.headers, f"{method} {path}: {reply.status} without its header {name}"
    schema = response.get("content", {}).get("application/json", {}).get("schema")
    if schema is not None:
        assert reply.headers.get_content_type() == "application/json"
        check_schema(reply.json(), schema, doc)


def app_routes(server: ApiServer) -> set[tuple[str, str]]:
    """(method, OpenAPI path) of every route of the server's app, read from aiohttp's router."""
    out = set()
    for route in server.app.router.routes():
        assert route.resource is not None
        info = route.resource.get_info()
        if "prefix" in info:
            path = info["prefix"].rstrip("/") + "/{filename}"
        else:
            path = info.get("formatter", info.get("path"))
        out.add((route.method.lower(), path))
    return out


# -- monitoring -----------------------------------------------------------------------------------
def test_health_and_status_of_a_running_session(live: tuple[Session, ApiServer]) -> None:
    session, server = live
    doc = call(server, "GET", "/openapi.json").json()
    health = call(server, "GET", "/health")
    assert health.status == 200, health.body
    assert health.json()["healthy"] is True and health.json()["mode"] == "active"
    check_documented(doc, "GET", "/health", health)

    wait_until(lambda: session.loop.stats.lateness.count > 0, "a timed tick")
    status = call(server, "GET", "/status")
    assert status.status == 200
    check_documented(doc, "GET", "/status", status)
    body = status.json()
    cfg = session.rig.config
    assert (body["rig"], body["kind"], body["mode"]) == ("beam-sim", "beam", "active")
    assert body["config_digest"] == cfg.digest()
    assert body["ticks"] >= 1 and body["learning"] is True and body["estopped"] is False
    assert body["period_s"] == pytest.approx(0.05)
    assert set(body["lateness_us"]) == {"p50", "p99", "max", "mean"}
    assert body["lateness_us"]["p50"] is not None
    assert body["backend_stats"] == {}  # the simulator has no link statistics
    model = body["model"]  # the drift watch of the beam's Kalman filter
    assert model["window_s"] == pytest.approx(5.0) and model["drift"] is False
    assert list(model["channels"]) == ["ball_position_m", "beam_angle_rad"]
    assert model["channels"]["beam_angle_rad"]["unit"] == "rad"


def test_health_is_503_before_the_first_tick_and_after_the_loop_stops() -> None:
    session = make_session()
    with serving(session) as server:
        before = call(server, "GET", "/health")
        assert before.status == 503
        assert before.json()["healthy"] is False and "not ticked" in before.json()["reason"]
        with running(session):
            assert call(server, "GET", "/health").status == 200
        # The loop stopped: within 3 periods (0.15 s) its last tick is too old.
        wait_until(lambda: call(server, "GET", "/health").status == 503, "/health to notice the stop")
        reason = call(server, "GET", "/health").json()["reason"]
        assert "no tick for" in reason or "'inactive'" in reason


def test_metrics_parse_as_prometheus_text(live: tuple[Session, ApiServer]) -> None:
    session, server = live
    wait_until(lambda: session.loop.stats.compute.count >= 3, "three timed ticks")
    reply = call(server, "GET", "/metrics")
    assert reply.status == 200 and reply.headers.get_content_type() == "text/plain"
    families = {f.name: f for f in text_string_to_metric_families(reply.body.decode())}
    rig = session.rig.config.rig.id
    # Every series says which rig it is, so that one Prometheus can scrape a fleet.
    unlabelled = [s for f in families.values() for s in f.samples if s.labels.get("rig") != rig]
    assert not unlabelled
    assert not any(name.endswith(("_us", "_ms")) for name in families), sorted(families)
    (info,) = families["hil_build_info"].samples
    assert families["hil_build_info"].type == "gauge" and info.value == 1.0
    assert set(info.labels) == {"rig", "version", "python", "rig_kind"}
    assert info.labels["python"] == platform.python_version() and info.labels["rig_kind"] == "beam"
    assert info.labels["version"]
    for name in ("hil_loop_lateness_seconds", "hil_loop_compute_seconds"):
        assert families[name].type == "histogram"
        samples = families[name].samples
        buckets = [s for s in samples if s.name == f"{name}_bucket"]
        edges = [s.labels["le"] for s in buckets]
        assert edges[-1] == "+Inf" and len(buckets) == 11
        assert [float(e) for e in edges[:-1]] == [e / 1e6 for e in LATENCY_EDGES_US]  # seconds
        assert edges[0] == "5e-05" and edges[-2] == "0.05"
        counts = [s.value for s in buckets]
        assert counts == sorted(counts), "cumulative bucket counts never decrease"
        count = next(s.value for s in samples if s.name == f"{name}_count")
        assert counts[-1] == count >= 3
    compute = {s.name: s.value for s in families["hil_loop_compute_seconds"].samples if "le" not in s.labels}
    mean_s = compute["hil_loop_compute_seconds_sum"] / compute["hil_loop_compute_seconds_count"]
    assert 0 < mean_s < session.loop.period_s, "the sum is in seconds: a tick computes within its period"
    for name in ("hil_loop_overruns", "hil_ticks", "hil_failures", "hil_frames_rejected"):
        assert families[name].type == "counter", name
    ticks = next(s.value for s in families["hil_ticks"].samples if s.name == "hil_ticks_total")
    assert 1 <= ticks <= session.progress.ticks
    assert families["hil_safety_trips"].type == "counter"
    modes = {s.labels["mode"]: s.value for s in families["hil_mode"].samples}
    assert modes == {"inactive": 0.0, "active": 1.0, "fault": 0.0, "estop": 0.0}
    assert families["hil_learning"].samples[0].value == 1.0
    assert families["hil_model_drift"].type == "gauge" and families["hil_model_drift"].samples[0].value == 0.0
    for name in ("hil_model_nis", "hil_model_innovation_bias"):
        assert families[name].type == "gauge"
        assert {s.labels["channel"] for s in families[name].samples} <= {"ball_position_m", "beam_angle_rad"}

    # A scraper asking for OpenMetrics gets it (and it parses too).
    om = call(server, "GET", "/metrics", headers={"Accept": "application/openmetrics-text; version=1.0.0"})
    assert om.status == 200 and om.headers.get_content_type() == "application/openmetrics-text"
    om_families = {f.name: f for f in openmetrics_families(om.body.decode())}
    assert {"hil_ticks", "hil_build_info", "hil_loop_lateness_seconds"} <= set(om_families)
    assert all(s.labels["rig"] == rig for f in om_families.values() for s in f.samples)


def test_metrics_name_the_rig_of_the_config() -> None:
    """Two daemons of a fleet scrape apart: the rig label is each config's rig id (no server needed)."""
    cfg = load_config(ROOT / "deploy" / "gripper-sim.toml")
    cfg = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, id="gripper-7"))
    clock = MonotonicClock()
    rig = build_rig(cfg, clock=clock, seed=0)
    session = Session(rig, clock, RunOptions(seed=0, max_ticks=1, checkpoints=False, resume=False))
    text = generate_latest(registry_for(session)).decode()
    families = {f.name: f for f in text_string_to_metric_families(text)}
    assert {s.labels["rig"] for f in families.values() for s in f.samples} == {"gripper-7"}
    assert families["hil_build_info"].samples[0].labels["rig_kind"] == "gripper"
    lateness = {s.name: s.value for s in families["hil_loop_lateness_seconds"].samples}
    assert lateness["hil_loop_lateness_seconds_count"] == 0.0  # no ticks yet: empty, not absent
    assert "hil_model_drift" not in families  # the raw filter has no model to watch


def test_config_is_redacted(tmp_path: Path) -> None:
    secrets = ("/etc/hil/SECRET-token-file", "/etc/hil/SECRET-key.pem", "/etc/hil/SECRET-ca.pem")
    config = tmp_path / "rig.toml"
    config.write_text(
        BEAM_SIM.read_text()
        + f'\n[telemetry]\ntoken_file = "{secrets[0]}"\n'
        + f'tls = {{ connect_private_key = "{secrets[1]}", root_ca_certificate = "{secrets[2]}", '
        + 'enable_mtls = "true" }\n'
    )
    with serving(make_session(config)) as server:  # the loop need not run for /config
        reply = call(server, "GET", "/config")
    assert reply.status == 200
    body = reply.json()
    assert not any(s in reply.body.decode() for s in secrets)
    telemetry = body["telemetry"]
    assert telemetry["token_file"] == "***"
    assert telemetry["tls"] == {
        "connect_private_key": "***",
        "root_ca_certificate": "***",
        "enable_mtls": "true",
    }
    assert body["rig"]["id"] == "beam-sim" and body["learner"]["sigma_max"] == "inf"

    # Nested, in lists, any case; ordinary keys untouched.
    assert redact({"a": [{"API_Key": 1, "keep": 2}], "Password": None, "x_certificate": "c"}) == {
        "a": [{"API_Key": "***", "keep": 2}],
        "Password": "***",
        "x_certificate": "***",
    }


# -- commands -------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", COMMANDS)
def test_commands_need_the_bearer_token(live: tuple[Session, ApiServer], path: str) -> None:
    session, server = live
    body = {"enabled": False} if path == "/learning" else {}
    missing = call(server, "POST", path, body)
    assert missing.status == 401 and "Bearer" in missing.headers["WWW-Authenticate"]
    assert call(server, "POST", path, body, headers={"Authorization": f"Basic {TOKEN}"}).status == 401
    assert call(server, "POST", path, body, headers={"Authorization": "Bearer"}).status == 401
    assert call(server, "POST", path, body, token="wrong").status == 403
    assert call(server, "POST", path, body, token=TOKEN + "x").status == 403
    assert call(server, "POST", path, body, headers={"Authorization": "Bearer tökén"}).status == 403
    assert "error" in call(server, "POST", path, body, token="wrong").json()
    assert not session.inbox, "a refused request must not reach the loop"
    assert session.mode == "active" and session.learning is True


def test_without_a_token_every_command_is_403() -> None:
    with running(make_session()) as session, serving(session, token=None) as server:
        for path in COMMANDS:
            for token in (None, TOKEN, ""):
                reply = call(server, "POST", path, {}, token=token)
                assert reply.status == 403, (path, token)
                assert "no token configured" in reply.json()["error"]
        assert not session.inbox


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("/learning", b"not json"),
        ("/learning", b"\xff\xfe{}"),
        ("/learning", b"[true]"),
        ("/learning", b"null"),
        ("/learning", b"{}"),
        ("/learning", b""),
        ("/learning", b'{"enabled": 1}'),
        ("/learning", b'{"enabled": "false"}'),
        ("/learning", b'{"enabled": null}'),
        ("/learning", b'{"enabled": false, "extra": true}'),
        ("/learning", b"[" * 50_000 + b"]" * 50_000),
        ("/crush", b'{"pressed": 0}'),
        ("/crush", b'{"enabled": true}'),
        ("/estop", b'{"now": true}'),
        ("/estop", b'"estop"'),
        ("/clear", b"{"),
    ],
)
def test_bad_bodies_are_400(live: tuple[Session, ApiServer], path: str, body: bytes) -> None:
    session, server = live
    reply = call(server, "POST", path, body, token=TOKEN, headers={"Content-Type": "application/json"})
    assert reply.status == 400, reply.body
    assert isinstance(reply.json()["error"], str)
    assert not session.inbox and session.mode == "active" and session.learning is True


def test_an_oversized_body_is_413(live: tuple[Session, ApiServer]) -> None:
    session, server = live
    reply = call(server, "POST", "/learning", b" " * (2 << 20), token=TOKEN)
    assert reply.status == 413 and not session.inbox
    check_documented(call(server, "GET", "/openapi.json").json(), "POST", "/learning", reply)


def test_estop_then_clear(live: tuple[Session, ApiServer]) -> None:
    session, server = live
    doc = call(server, "GET", "/openapi.json").json()
    estop = call(server, "POST", "/estop", token=TOKEN)  # an empty body is fine
    assert estop.status == 200, estop.body
    check_documented(doc, "POST", "/estop", estop)
    assert estop.json()["ok"] is True and estop.json()["command"] == "estop"
    assert isinstance(estop.json()["tick"], int)
    assert session.rig.safety.estopped  # applied before the reply
    wait_until(lambda: session.mode == "estop", "mode estop")
    health = call(server, "GET", "/health")
    assert health.status == 503 and health.json()["mode"] == "estop"
    assert "estop" in health.json()["reason"]
    metrics = text_string_to_metric_families(call(server, "GET", "/metrics").body.decode())
    modes = next(f for f in metrics if f.name == "hil_mode").samples
    assert {s.labels["mode"]: s.value for s in modes}["estop"] == 1.0
    assert call(server, "GET", "/status").json()["estopped"] is True

    clear = call(server, "POST", "/clear", {}, token=TOKEN)
    assert clear.status == 200 and clear.json()["was_latched"] is True
    check_documented(doc, "POST", "/clear", clear)
    wait_until(lambda: session.mode == "active", "mode active again")
    wait_until(lambda: call(server, "GET", "/health").status == 200, "healthy again")


def test_learning_toggles(live: tuple[Session, ApiServer]) -> None:
    session, server = live
    off = call(server, "POST", "/learning", {"enabled": False}, token=TOKEN)
    assert off.status == 200 and off.json()["learning"] is False
    assert session.learning is False  # applied by the loop before the reply
    assert call(server, "GET", "/status").json()["learning"] is False
    on = call(server, "POST", "/learning", {"enabled": True}, token=TOKEN)
    assert on.status == 200 and session.learning is True


def test_crush_on_the_beam_is_refused_by_the_loop(live: tuple[Session, ApiServer]) -> None:
    _, server = live
    doc = call(server, "GET", "/openapi.json").json()
    reply = call(server, "POST", "/crush", {"pressed": True}, token=TOKEN)
    assert reply.status == 409
    check_documented(doc, "POST", "/crush", reply)
    assert reply.json()["ok"] is False and "operator button" in reply.json()["error"]


def test_a_command_the_loop_does_not_apply_is_503() -> None:
    session = make_session()  # never run: nothing drains the inbox
    with serving(session, command_timeout_s=0.2) as server:
        started = time.monotonic()
        reply = call(server, "POST", "/estop", token=TOKEN)
        assert reply.status == 503 and "not applied within 0.2 s" in reply.json()["error"]
        assert 0.2 <= time.monotonic() - started < 2.0
    assert not session.rig.safety.estopped


def test_stop_is_prompt_with_a_command_waiting() -> None:
    session = make_session()
    server = ApiServer(session, TOKEN, "127.0.0.1", 0)  # the default 2 s command timeout
    server.start()
    replies: list[Reply | BaseException] = []

    def post() -> None:
        try:
            replies.append(call(server, "POST", "/estop", token=TOKEN))
        except (OSError, http.client.HTTPException) as exc:  # a cancelled request may just close
            replies.append(exc)

    client = threading.Thread(target=post, name="test-client")
    client.start()
    try:
        wait_until(lambda: bool(session.inbox), "the command to be queued")
        started = time.monotonic()
        server.stop()
        assert time.monotonic() - started < 1.5
    finally:
        server.stop()
        client.join(5.0)
    assert replies and (not isinstance(replies[0], Reply) or replies[0].status == 503)


def test_server_start_errors_and_port() -> None:
    session = make_session()
    with serving(session) as first:
        assert first.port > 0 and first.url == f"http://127.0.0.1:{first.port}"
        taken = ApiServer(session, TOKEN, "127.0.0.1", first.port)
        with pytest.raises(OSError):
            taken.start()
        taken.stop()
        with pytest.raises(RuntimeError, match="single-use"):
            first.start()
    with pytest.raises(ValueError, match="command_timeout_s"):
        build_app(session, token=TOKEN, command_timeout_s=0)


# -- the OpenAPI document -------------------------------------------------------------------------
def test_openapi_documents_exactly_the_routes(live: tuple[Session, ApiServer]) -> None:
    _, server = live
    reply = call(server, "GET", "/openapi.json")
    assert reply.status == 200
    doc = reply.json()
    assert doc == json.loads(json.dumps(openapi_document(server.app)))
    assert doc["openapi"].startswith("3.1") and doc["info"]["title"] and doc["info"]["version"]
    documented = {(m, p) for p, item in doc["paths"].items() for m in item}
    assert documented == app_routes(server), "every route documented, and only routes"
    assert documented >= API_ROUTES
    scheme = doc["components"]["securitySchemes"]["bearerAuth"]
    assert (scheme["type"], scheme["scheme"]) == ("http", "bearer")
    op_ids = [op["operationId"] for item in doc["paths"].values() for op in item.values()]
    assert len(op_ids) == len(set(op_ids))
    for path, item in doc["paths"].items():
        for method, op in item.items():
            assert op["responses"], (method, path)
            for code in op["responses"]:
                assert code == "default" or (code.isdigit() and len(code) == 3)
            if (method, path) in API_ROUTES and method == "post":
                assert op["security"] == [{"bearerAuth": []}]
                assert {"200", "400", "401", "403", "409", "503"} <= set(op["responses"])
                schema = op["requestBody"]["content"]["application/json"]["schema"]
                assert schema["type"] == "object" and schema["additionalProperties"] is False
    # Every $ref resolves.
    refs: list[str] = []

    def collect(node: Any) -> None:
        if isinstance(node, dict):
            refs.extend([node["$ref"]] if "$ref" in node else [])
            for v in node.values():
                collect(v)
        elif isinstance(node, list):
            for v in node:
                collect(v)

    collect(doc)
    assert refs
    for ref in refs:
        resolve({"$ref": ref}, doc)
    learning = doc["paths"]["/learning"]["post"]["requestBody"]
    assert learning["required"] is True
    assert learning["content"]["application/json"]["schema"]["required"] == ["enabled"]


def test_openapi_declares_the_dashboards_answers(live: tuple[Session, ApiServer]) -> None:
    """/ws: 101 for a handshake, 400 for a plain GET, 403 for a foreign Origin; the files: 200 and
    404; every read but /health and /ws: the read limiter's 429."""
    _, server = live
    doc = call(server, "GET", "/openapi.json").json()
    handshake = {
        "Connection": "Upgrade",
        "Upgrade": "websocket",
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
    }
    ws = doc["paths"]["/ws"]["get"]
    assert set(ws["responses"]) == {"101", "400", "403"}
    for param in ws["parameters"]:
        assert param["in"] == "header" and param["required"]
        assert re.fullmatch(param["schema"].get("pattern", ".*"), handshake[param["name"]]), param
    upgraded = call(server, "GET", "/ws", headers=handshake)  # the connection closes after the reply
    assert upgraded.status == 101
    check_documented(doc, "GET", "/ws", upgraded)
    plain = call(server, "GET", "/ws")
    assert plain.status == 400
    check_documented(doc, "GET", "/ws", plain)
    foreign = call(server, "GET", "/ws", headers={**handshake, "Origin": "http://evil.example"})
    assert foreign.status == 403
    check_documented(doc, "GET", "/ws", foreign)

    for template, name in (("/static/{name}", "dashboard.js"), ("/static/vendor/{name}", "uPlot.min.css")):
        assert doc["paths"][template]["get"]["parameters"][0]["schema"]["enum"]
        for method in ("GET", "HEAD"):
            found = call(server, method, template.format(name=name))
            assert found.status == 200
            check_documented(doc, method, template, found)
            missing = call(server, method, template.format(name="nothing.js"))
            assert missing.status == 404
            check_documented(doc, method, template, missing)
    check_documented(doc, "GET", "/", call(server, "GET", "/"))
    for path, item in doc["paths"].items():
        for method, op in item.items():
            if method != "post":  # a command's 429 is the token check's
                limited = path not in ("/health", "/ws")
                assert ("429" in op["responses"]) == limited, (method, path)
    health = doc["paths"]["/health"]["get"]["responses"]
    assert set(health) == {"200", "503"}
    assert "reason" in doc["components"]["schemas"]["Unhealthy"]["required"]


# -- property: requests generated from the OpenAPI document never get a 5xx -----------------------
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
# http.client sends header values as latin-1 and refuses line breaks: printable latin-1 only.
HEADER_TEXT = st.text(
    st.characters(codec="latin-1", exclude_categories=("Cc",)),
    max_size=40,
)
HEADER_NAME = st.text(st.sampled_from("abcdefghijklmnopqrstuvwxyz-ABCXYZ0123456789"), min_size=1, max_size=12)
PATH_TEXT = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), max_size=20)


def values_of(schema: dict[str, Any], doc: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Values that satisfy ``schema`` (the keywords the document's request bodies use)."""
    schema = resolve(schema, doc)
    kind = schema.get("type")
    if kind == "object":
        props = schema.get("properties", {})
        required = set(schema.get("required", []))
        return st.fixed_dictionaries(
            {k: values_of(v, doc) for k, v in props.items() if k in required},
            optional={k: values_of(v, doc) for k, v in props.items() if k not in required},
        )
    if kind == "boolean":
        return st.booleans()
    if kind == "integer":
        return st.integers()
    if kind == "number":
        return st.floats(allow_nan=False, allow_infinity=False)
    if kind == "string":
        return st.text(max_size=20)
    return JSON_VALUES


def near_misses(schema: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Objects with the schema's keys (and others) holding any JSON: wrong types, unknown keys."""
    keys = list(schema.get("properties", {})) or ["enabled"]
    return st.dictionaries(st.sampled_from(keys) | st.text(max_size=8), JSON_VALUES, max_size=3)


def bodies(op: dict[str, Any], doc: dict[str, Any]) -> st.SearchStrategy[bytes | None]:
    schema = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
    encoded = st.builds(lambda v: json.dumps(v).encode(), JSON_VALUES)
    broken: list[st.SearchStrategy[bytes | None]] = [st.none(), encoded, st.binary(max_size=64)]
    if schema is None:
        return st.one_of(broken)
    valid = st.builds(lambda v: json.dumps(v).encode(), values_of(schema, doc))
    broken.append(st.builds(lambda v: json.dumps(v).encode(), near_misses(resolve(schema, doc))))
    # Valid bodies a third of the time, so the loop's answers (200, 409) come up often.
    return st.integers(0, 2).flatmap(lambda i: valid if i == 0 else st.one_of(broken))


def headers_strategy() -> st.SearchStrategy[dict[str, str]]:
    """Headers: the right token often (else the loop is never reached), wrong ones, garbage."""
    valid = st.sampled_from([f"Bearer {TOKEN}", f"bearer  {TOKEN} "])
    invalid = st.one_of(
        st.none(),
        st.sampled_from(["Bearer wrong", f"Basic {TOKEN}", "Bearer", "", f"Bearer {TOKEN}x"]),
        st.builds(lambda t: f"Bearer {t}", HEADER_TEXT),
        HEADER_TEXT,
    )
    # Mostly the right token: behind a wrong one the body handling and the loop are never reached.
    authorization = st.integers(0, 9).flatmap(lambda i: valid if i < 6 else invalid)
    content_type = st.sampled_from(["application/json", "text/plain", "application/x-www-form-urlencoded"])
    accept = st.sampled_from(["*/*", "application/json", "application/openmetrics-text; version=1.0.0"])
    extra = st.dictionaries(HEADER_NAME.map(lambda n: f"X-{n}"), HEADER_TEXT, max_size=2)
    return st.builds(
        lambda auth, others, extra: {
            **extra,
            **others,
            **({} if auth is None else {"Authorization": auth}),
        },
        authorization,
        st.fixed_dictionaries(
            {}, optional={"Content-Type": content_type | HEADER_TEXT, "Accept": accept | HEADER_TEXT}
        ),
        extra,
    )


@dataclass(frozen=True)
class GeneratedRequest:
    method: str
    path: str  # as sent (parameters filled in, quoted)
    template: str | None  # the document's path when it is one of its routes
    body: bytes | None
    headers: dict[str, str]


def requests_from(doc: dict[str, Any]) -> st.SearchStrategy[GeneratedRequest]:
    """Requests for the document's operations (valid and broken bodies and headers), the same
    paths with other methods, and paths the document does not have."""

    def fill(template: str, op: dict[str, Any]) -> st.SearchStrategy[str]:
        params = [p["name"] for p in op.get("parameters", []) if p["in"] == "path"]
        if not params:
            return st.just(template)
        return st.fixed_dictionaries({p: PATH_TEXT for p in params}).map(
            lambda vals: template.format(**{k: urllib.parse.quote(v, safe="") for k, v in vals.items()})
        )

    documented: list[st.SearchStrategy[GeneratedRequest]] = []
    for template, item in doc["paths"].items():
        for method, op in item.items():
            documented.append(
                st.builds(
                    GeneratedRequest,
                    method=st.just(method.upper()),
                    path=fill(template, op),
                    template=st.just(template),
                    body=bodies(op, doc),
                    headers=headers_strategy(),
                )
            )
    methods = st.sampled_from(["GET", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "HEAD"])
    plain = sorted(p for p in doc["paths"] if "{" not in p)
    # The document's paths with any method (mostly undocumented ones: 405), and unknown paths.
    other_methods = st.builds(
        lambda method, path, body, headers: GeneratedRequest(method, path, path, body, headers),
        methods,
        st.sampled_from(plain),
        st.none() | st.binary(max_size=32),
        headers_strategy(),
    )
    unknown_paths = st.builds(
        GeneratedRequest,
        method=methods,
        path=PATH_TEXT.map(lambda p: "/" + urllib.parse.quote(p)),
        template=st.none(),
        body=st.none() | st.binary(max_size=32),
        headers=headers_strategy(),
    )
    return st.one_of(*documented, other_methods, unknown_paths)


PROPERTY_EXAMPLES = 300


def test_requests_generated_from_the_openapi_document_never_get_a_5xx() -> None:
    # Without the read and auth limits: the property sends requests far faster than any client
    # (the 429 tests show the limits).
    with running(make_session()) as session, serving(session, limits=False) as server:
        doc = call(server, "GET", "/openapi.json").json()
        seen: set[tuple[str, str | None, int]] = set()

        @settings(
            max_examples=PROPERTY_EXAMPLES,
            deadline=None,
            suppress_health_check=[HealthCheck.too_slow],
        )
        @given(request=requests_from(doc))
        def check(request: GeneratedRequest) -> None:
            reply = call(server, request.method, request.path, request.body, request.headers)
            template = request.template
            if template is None and urllib.parse.unquote(request.path) in doc["paths"]:
                template = urllib.parse.unquote(request.path)  # an "unknown" path that is a route
            seen.add((request.method, template, reply.status))
            # The only 5xx allowed: /health's documented 503 (the property's e-stops make it so).
            if reply.status >= 500:
                assert (request.method, template) == ("GET", "/health"), (request, reply)
            if template is None:
                return
            if request.method.lower() in doc["paths"][template]:
                check_documented(doc, request.method, template, reply)
            else:
                assert reply.status == 405, (request, reply.status)

        check()
        assert session.session_ticks > 0
    # The generator reached the interesting answers, not only refusals.
    statuses = {status for _, _, status in seen}
    assert {200, 400, 401, 403, 404, 405} <= statuses, statuses


def test_a_withdrawn_command_is_never_applied_later() -> None:
    """A client told 503 "not applied" must not see the e-stop (or a clear) happen afterwards."""
    session = make_session()  # not running yet: nothing drains the inbox
    with serving(session, command_timeout_s=0.2) as server:
        reply = call(server, "POST", "/estop", token=TOKEN)
        assert reply.status == 503 and "withdrawn" in reply.json()["error"]
    cmd = session.inbox.take()
    assert cmd is not None and cmd.claim() is False  # the loop would skip it


def test_a_token_in_a_malformed_header_never_reaches_the_log(
    live: tuple[Session, ApiServer], caplog: pytest.LogCaptureFixture
) -> None:
    import socket

    _, server = live
    caplog.set_level(logging.DEBUG)
    for tail in ("\x00", "\x01garbage", " \x7f"):
        with socket.create_connection(("127.0.0.1", server.port), timeout=5.0) as sock:
            sock.sendall(
                f"POST /estop HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}{tail}\r\n"
                "Content-Length: 0\r\n\r\n".encode("latin-1")
            )
            reply = sock.recv(65536)
        assert reply.split(b" ", 2)[1].startswith(b"4"), reply[:80]
        assert TOKEN.encode() not in reply  # nor echoed back in the error page
    assert TOKEN not in caplog.text
    assert call(server, "GET", "/health").status in (200, 503)


def test_failed_authentication_is_throttled_per_peer(live: tuple[Session, ApiServer]) -> None:
    from hil.service.http_guard import AUTH_FAILURES_PER_WINDOW

    session, server = live
    for _ in range(AUTH_FAILURES_PER_WINDOW):
        assert call(server, "POST", "/estop", {}, token="wrong").status == 403
    # Used up: refused unchecked, even with the right token, and nothing reaches the loop.
    blocked = call(server, "POST", "/estop", {}, token=TOKEN)
    assert blocked.status == 429 and blocked.headers["Retry-After"] == "60"
    check_documented(call(server, "GET", "/openapi.json").json(), "POST", "/estop", blocked)
    assert not session.rig.safety.estopped
    assert call(server, "GET", "/health").status in (200, 503)  # reads are not throttled


def test_auth_throttle_window_on_an_injected_clock() -> None:
    from hil.service.http_guard import AUTH_FAILURES_PER_WINDOW, AUTH_WINDOW_S, AuthThrottle

    now = [0.0]
    throttle = AuthThrottle(now=lambda: now[0])
    for _ in range(AUTH_FAILURES_PER_WINDOW):
        assert not throttle.blocked("10.0.0.1")
        throttle.failed("10.0.0.1", "wrong token")
    assert throttle.blocked("10.0.0.1") and not throttle.blocked("10.0.0.2")
    now[0] += AUTH_WINDOW_S
    assert not throttle.blocked("10.0.0.1")


def test_health_reports_an_estop_marker_that_cannot_be_written(tmp_path: Path) -> None:
    """A lost e-stop marker is an error, not silence: /health says what is not on disk."""
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the checkpoint directory should be\n")
    cfg = load_config(BEAM_SIM)
    clock = MonotonicClock()
    rig = build_rig(cfg, clock=clock, seed=0)
    options = RunOptions(seed=0, duration_s=SESSION_DURATION_S, checkpoints=True, resume=False)
    session = Session(rig, clock, options, checkpoint_dir=blocker / "ckpt")
    with running(session), serving(session) as server:
        assert call(server, "POST", "/estop", {}, token=TOKEN).status == 200
        wait_until(lambda: "e-stop marker" in call(server, "GET", "/health").body.decode(), "/health to say")
        health = call(server, "GET", "/health")
        assert health.status == 503 and "e-stop marker not written" in health.json()["reason"]
        assert session.rig.safety.estopped  # the latch in memory holds


def test_an_idle_connection_flood_cannot_lock_health_out(
    live: tuple[Session, ApiServer], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Slow-header connections beyond the cap make room for new ones: /health is answered."""
    import socket

    import hil.service.http_guard as guard

    monkeypatch.setattr(guard, "MAX_CONNECTIONS", 16)
    _, server = live
    idle = []
    try:
        for _ in range(48):
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
            sock.sendall(b"GET /status HTTP/1.1\r\nX-Slow: 1\r\n")  # and never the end of the header
            idle.append(sock)
        for _ in range(5):
            started = time.monotonic()
            assert call(server, "GET", "/health").status in (200, 503)
            assert time.monotonic() - started < 2.0
        # The server closed the oldest idle ones to stay at the cap.
        closed = 0
        for sock in idle:
            sock.settimeout(0.2)  # a close already sent arrives at once; an open socket times out
            try:
                closed += sock.recv(1) == b""
            except ConnectionResetError:
                closed += 1
            except TimeoutError:
                pass
        assert 48 - 16 <= closed < 48
    finally:
        for sock in idle:
            sock.close()


def test_a_slow_header_is_cut_off_at_the_deadline(
    live: tuple[Session, ApiServer], monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    import hil.service.http_guard as guard

    monkeypatch.setattr(guard, "HEADER_TIMEOUT_S", 0.3)
    _, server = live
    with socket.create_connection(("127.0.0.1", server.port), timeout=5.0) as sock:
        started = time.monotonic()
        sock.sendall(b"GET /status HTTP/1.1\r\n")
        with contextlib.suppress(ConnectionResetError):  # closed: EOF or reset
            assert sock.recv(1) == b""  # waits on the server's close, bounded by the 5 s timeout
        assert 0.25 <= time.monotonic() - started < 4.0


def test_a_read_flood_from_one_peer_is_answered_429_and_commands_still_pass(
    live: tuple[Session, ApiServer], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hil.service.http_guard as guard
    from hil.service.http_guard import READ_BURST_PER_PEER

    monkeypatch.setattr(guard, "READ_TARPIT_S", 0.0)  # the pause is for floods, not for this test
    monkeypatch.setattr(guard, "READS_PER_S_PER_PEER", 1e-6)  # no refill: however slow this machine is
    session, server = live
    doc = openapi_document(server.app)  # not read over HTTP: that would take from the burst
    statuses = [call(server, "GET", "/status").status for _ in range(int(READ_BURST_PER_PEER) + 20)]
    assert statuses.count(200) == int(READ_BURST_PER_PEER) and statuses.count(429) == 20
    assert call(server, "GET", "/health").status in (200, 503)  # never limited
    monkeypatch.setattr(guard, "READ_TARPIT_S", 0.2)
    started = time.monotonic()
    limited = call(server, "GET", "/metrics")
    assert limited.status == 429 and limited.headers["Retry-After"] == "1"
    check_documented(doc, "GET", "/metrics", limited)
    for path in ("/", "/static/dashboard.js"):  # the dashboard's reads are limited, and say so
        template = "/static/{name}" if path.startswith("/static") else path
        check_documented(doc, "GET", template, call(server, "GET", path))
    assert time.monotonic() - started >= 0.2  # answered after the pause
    # Authenticated commands are not reads: the e-stop gets through the flood.
    assert call(server, "POST", "/estop", {}, token=TOKEN).status == 200
    assert session.rig.safety.estopped


def test_read_limiter_buckets_on_an_injected_clock() -> None:
    from hil.service.http_guard import READ_BURST_PER_PEER, READS_PER_S_PER_PEER, ReadLimiter

    now = [0.0]
    limiter = ReadLimiter(now=lambda: now[0])
    assert all(limiter.allow("a") for _ in range(int(READ_BURST_PER_PEER)))
    assert not limiter.allow("a")
    assert limiter.allow("b")  # another peer has its own bucket
    now[0] += 1.0
    assert sum(limiter.allow("a") for _ in range(100)) == int(READS_PER_S_PER_PEER)
