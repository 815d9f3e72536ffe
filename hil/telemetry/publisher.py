"""Telemetry over Eclipse Zenoh, and the few remote commands a rig accepts (docs/icd.md).

The loop hands each tick's numbers to :meth:`Telemetry.publish_tick`, which only appends a tuple to
a bounded queue (a few microseconds); everything else happens on the telemetry thread: opening the
Zenoh session (and retrying while no router answers), JSON encoding, publishing with congestion
control DROP at a priority per key, the 1 Hz ``stats``, the ``status`` queryable and the liveliness
token ``hil/<rig>/alive``. A missing router, a slow subscriber or any Zenoh error never blocks or
kills the loop: it is counted and reported in ``stats`` and the run summary.

Remote commands (``hil/<rig>/cmd/{estop,clear,learning,crush}``) are queryables. Each query must
be signed with the rig's token (from a 0600 file named in the config; :mod:`hil.telemetry.command_auth`: an
HMAC over the command, rig, time and a nonce, checked against a replay window); a query that is
not, or is malformed, is refused with the reason and recorded as an event (rate-limited).
Accepted commands go to the loop, which applies them at its next tick; only then is the query
answered (signed by the daemon), with the tick it took effect on.

Keys (``hil/<rig_id>/...``): ``telemetry`` (every tick), ``episode`` (each failure), ``event``,
``stats`` (1 Hz), ``status`` (queryable), ``alive`` (liveliness), ``cmd/*`` (queryables). A tick
names its values (:meth:`Telemetry.describe`): each sensor reading is a field named by its sensor
(``ball_position_m``), the estimate an object ``filtered`` keyed by the estimate's names; ``status``
lists both with their units.
"""

from __future__ import annotations

import json
import math
import os
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil.common.errors import ConfigError
from hil.common.jsonsafe import jsonable
from hil.core.control import COMMANDS, CommandInbox
from hil.core.ports import TickRow
from hil.telemetry.command_auth import CommandVerifier
from hil.telemetry.tick_message import checked_names, tick_message

COMMAND_TIMEOUT_S = 2.0  # a command the loop has not applied by then is answered as not applied
STATS_PERIOD_S = 1.0
DRAIN_PERIOD_S = 0.005  # the telemetry thread wakes this often (batching: no per-tick wake-up)
MAX_COMMAND_BYTES = 4096  # a signed command is ~200 bytes
REFUSED_EVENTS_PER_S = 10  # command_refused events per second at most (the rest are counted)


def read_token(path: str | Path) -> str:
    """The rig's command token from ``path``, which must be readable by its owner only.

    Raises:
        ConfigError: if the file is missing, larger than 4 KiB, readable by group or others (like
            ssh keys), owned by another user, not UTF-8, empty, more than one printable token, or
            weaker than :data:`MIN_TOKEN_BITS`; the message never repeats the token.
    """
    p = Path(path)
    key = "telemetry.token_file"
    try:
        st = p.stat()
        if st.st_size > MAX_TOKEN_FILE_BYTES:
            raise ConfigError(str(p), key, f"is {st.st_size} bytes: a token file holds one short line")
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(str(p), key, f"cannot read the token: {exc.strerror}") from exc
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        mode = stat.S_IMODE(st.st_mode)
        raise ConfigError(str(p), key, f"is mode {mode:04o}: make it 0600 (chmod 600 {p})")
    if st.st_uid != os.geteuid():
        raise ConfigError(str(p), key, f"is owned by uid {st.st_uid}, not by the daemon's uid {os.geteuid()}")
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ConfigError(str(p), key, "is not UTF-8 text") from None
    if not text:
        raise ConfigError(str(p), key, "is empty")
    if any(not c.isprintable() or c.isspace() for c in text):
        raise ConfigError(str(p), key, "holds whitespace or control characters: one token on one line")
    if token_bits(text) < MIN_TOKEN_BITS:
        raise ConfigError(
            str(p),
            key,
            f"is too weak (~{token_bits(text):.0f} bits, at least {MIN_TOKEN_BITS} needed): make one with "
            "python3 -c 'import secrets; print(secrets.token_urlsafe(32))'",
        )
    return text


MIN_TOKEN_BITS = 128
MAX_TOKEN_FILE_BYTES = 4096


def token_bits(token: str) -> float:
    """A generous estimate of a token's strength, bits: its length times log2 of the alphabet of
    the character classes it uses (lower, upper, digits, punctuation, other). A repeated character
    counts once per distinct character at most."""
    classes = (
        (str.islower, 26),
        (str.isupper, 26),
        (str.isdigit, 10),
    )
    alphabet = 0
    for test, size in classes:
        if any(test(c) for c in token):
            alphabet += size
    if any(not (c.isalnum()) for c in token):
        alphabet += 32
    distinct = len(set(token))
    return min(len(token), 4 * distinct) * math.log2(max(alphabet, 2))


class Telemetry:
    """The rig's telemetry publisher and command server (see the module docstring).

    Args:
        config: the ``[telemetry]`` section.
        rig_id: the rig's id (the keys' second level).
        token: the command token (None: commands are refused with "no token configured").
        inbox: where accepted commands go (the session's); a new one if None.
        zenoh_config: a ready ``zenoh.Config`` (tests); default built from ``config``.
    """

    def __init__(
        self,
        config: Any,
        rig_id: str,
        *,
        token: str | None = None,
        inbox: CommandInbox | None = None,
        zenoh_config: Any = None,
    ) -> None:
        self.config = config
        self.rig_id = rig_id
        self.prefix = f"hil/{rig_id}"
        self._verifier = CommandVerifier(token, rig_id) if token is not None else None
        self._signed_nonce: str | None = None
        self._zconfig = zenoh_config
        self._ticks: deque[tuple[Any, ...]] = deque()
        self._sensor_names: tuple[str, ...] = ()  # the tick's field of each obs entry (describe)
        self._state_names: tuple[str, ...] = ()  # the key in "filtered" of each estimate entry
        self._other: deque[tuple[str, dict[str, Any]]] = deque()
        self._maxlen = config.queue_size
        self.inbox = inbox if inbox is not None else CommandInbox()
        # (command, query, the last tick the loop had finished when the query arrived)
        self._queries: deque[tuple[str, Any, int | None]] = deque()
        self.last_tick: int | None = None  # the last tick the loop handed over (publish_tick)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{rig_id}", daemon=True)
        self._cmd_thread = self._command_thread()
        self._cmd_wake = threading.Event()
        self._cmd_started = False
        self._refused_window_s = -math.inf
        self._refused_in_window = 0
        self._refused_suppressed = 0
        self.stats_provider: Callable[[], dict[str, Any]] | None = None
        self.status_provider: Callable[[], dict[str, Any]] | None = None
        self.last_stats: dict[str, Any] | None = None
        self._window: list[
            tuple[float, float]
        ] = []  # (lateness, compute) us of the ticks since the last stats
        self.counters = {
            "queued": 0,
            "published": 0,
            "dropped": 0,
            "errors": 0,
            "open_attempts": 0,
            "commands_accepted": 0,
            "commands_refused": 0,
            "command_thread_restarts": 0,
            # Stats periods (1 s) in which the session was open but reached no router or peer: a put
            # to nobody neither raises nor drops, so this is how a lost router shows.
            "seconds_unreached": 0,
        }
        self.remote_nodes: int | None = None  # routers + peers the session reaches (None: unknown)
        self.last_error = ""
        self.session: Any = None
        self._started = time.monotonic()

    def describe(self, sensors: Sequence[tuple[str, str]], state: Sequence[tuple[str, str]]) -> None:
        """Name the ticks' values: each ``obs`` entry becomes the tick's field named by its sensor,
        each ``filtered`` entry a key of its ``filtered`` object (both given as (name, unit), in
        order; the units are in ``status``). Call before the first tick.

        Raises:
            ValueError: a name that is no plain identifier, is one of the tick's own fields
                (:data:`hil.common.tick_fields.TICK_FIELDS`) or comes twice.
        """
        self._sensor_names = checked_names(sensors, "sensor")
        self._state_names = checked_names(state, "estimate")

    # -- the loop side (cheap, never blocks) ---------------------------------------------------
    def publish_tick(self, row: TickRow) -> None:
        """Queue one tick's telemetry (its compute time goes to ``stats``); dropped (and counted)
        when the queue is full."""
        self.last_tick = row[1]  # before the drop test: what a command's reply quotes as received
        if len(self._ticks) >= self._maxlen:
            self.counters["dropped"] += 1
            return
        self._ticks.append(row)
        self.counters["queued"] += 1

    def publish(self, kind: str, payload: dict[str, Any]) -> None:
        """Queue an ``episode`` or ``event`` message (never dropped for room: they are rare)."""
        self._other.append((kind, payload))

    # -- life cycle ------------------------------------------------------------------------------
    def start(self) -> None:
        self._started = time.monotonic()
        self._thread.start()
        self._cmd_thread.start()
        self._cmd_started = True

    def close(self) -> None:
        """Publish what is queued, undeclare everything and close the session (idempotent)."""
        self._stop.set()
        self._cmd_wake.set()
        for t in (self._thread, self._cmd_thread):
            if t.is_alive():
                t.join(timeout=5.0)

    def stats(self) -> dict[str, Any]:
        return {
            **self.counters,
            "connected": self.session is not None,
            "remote_nodes": self.remote_nodes,
            "last_error": self.last_error,
        }

    # -- the telemetry thread --------------------------------------------------------------------
    def _zenoh_config(self) -> Any:
        import zenoh

        if self._zconfig is not None:
            return self._zconfig
        c = self.config
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(c.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(c.connect)))
        # None: the config left it to the rig's port slot; hil run passes the resolved endpoints
        # (hil.config.ports.zenoh_listen), this is the same rule for a rig without [rig] port_slot.
        listen = c.listen if c.listen is not None else _derived_listen(c.mode, self.rig_id)
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(c.multicast_scouting))
        for key, value in c.tls.items():
            # Zenoh's switches (enable_mtls, verify_name_on_connect) are booleans; TOML gives strings.
            text = value.lower() if value.lower() in ("true", "false") else json.dumps(value)
            conf.insert_json5(f"transport/link/tls/{key}", text)
        return conf

    def _open(self) -> bool:
        import zenoh

        self.counters["open_attempts"] += 1
        try:
            session = zenoh.open(self._zenoh_config())
        except Exception as exc:  # zenoh raises ZError (no router reachable in client mode, port in use)
            self.last_error = f"open: {exc}"
            return False
        try:
            self._declare(session)
        except Exception as exc:
            self.last_error = f"declare: {exc}"
            session.close()
            return False
        self.session = session
        return True

    def _declare(self, session: Any) -> None:
        import zenoh

        p = self.prefix
        json_enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP
        self._pubs = {
            "telemetry": session.declare_publisher(
                f"{p}/telemetry", encoding=json_enc, congestion_control=drop, priority=zenoh.Priority.DATA_LOW
            ),
            "stats": session.declare_publisher(
                f"{p}/stats", encoding=json_enc, congestion_control=drop, priority=zenoh.Priority.DATA_HIGH
            ),
            "episode": session.declare_publisher(
                f"{p}/episode", encoding=json_enc, congestion_control=drop, priority=zenoh.Priority.DATA_HIGH
            ),
            "event": session.declare_publisher(
                f"{p}/event",
                encoding=json_enc,
                congestion_control=drop,
                priority=zenoh.Priority.INTERACTIVE_LOW,
            ),
        }
        self._token_decl = session.liveliness().declare_token(f"{p}/alive")
        self._queryables = [session.declare_queryable(f"{p}/status", self._on_status)]
        for name in COMMANDS:
            self._queryables.append(
                session.declare_queryable(f"{p}/cmd/{name}", lambda q, n=name: self._on_command_query(n, q))
            )

    def _run(self) -> None:
        backoff = 0.1
        next_open = 0.0
        next_stats = time.monotonic() + STATS_PERIOD_S
        while True:
            stopping = self._stop.is_set()
            now = time.monotonic()
            if self.session is None and now >= next_open and not stopping:
                if self._open():
                    backoff = 0.1
                else:
                    next_open = now + backoff
                    backoff = min(backoff * 2, 5.0)
            self._drain()
            self._supervise_commands()
            if now >= next_stats:
                next_stats = now + STATS_PERIOD_S
                self._publish_stats()
            if stopping:
                break
            self._stop.wait(DRAIN_PERIOD_S)
        self._shutdown_session()

    def _put(self, kind: str, payload: dict[str, Any]) -> None:
        if self.session is None:
            self.counters["dropped"] += 1
            return
        try:
            self._pubs[kind].put(json.dumps(payload, separators=(",", ":"), allow_nan=False))
            self.counters["published"] += 1
        except Exception as exc:
            self.counters["errors"] += 1
            self.last_error = f"put {kind}: {exc}"

    def _drain(self) -> None:
        ticks, other = self._ticks, self._other
        while other:
            kind, payload = other.popleft()
            self._put(kind, jsonable(payload))
        window = self._window
        sensor_names, state_names = self._sensor_names, self._state_names
        while ticks:
            row = ticks.popleft()
            window.append((row[9], row[10]))  # lateness, compute
            self._put("telemetry", tick_message(row, sensor_names, state_names))

    def _publish_stats(self) -> None:
        if self.stats_provider is None:
            return
        try:
            payload = jsonable(self.stats_provider())
        except Exception as exc:  # a racing read of the loop's numbers: skip this second
            self.counters["errors"] += 1
            self.last_error = f"stats: {exc}"
            return
        self.remote_nodes = self._count_remote_nodes()
        if self.remote_nodes == 0:
            self.counters["seconds_unreached"] += 1
        payload["telemetry"] = {k: self.counters[k] for k in ("queued", "published", "dropped")}
        payload["telemetry"]["remote_nodes"] = self.remote_nodes
        # The loop's timing over the last second, from the ticks drained since the last stats.
        window, self._window = self._window, []
        loop = payload.setdefault("loop", {})
        for name, column in (("lateness_us", 0), ("compute_us", 1)):
            values = sorted(w[column] for w in window)
            loop[name] = _percentiles(values)
        self.last_stats = payload
        self._put("stats", payload)

    def _count_remote_nodes(self) -> int | None:
        """Routers and peers the open session is connected to, or None without a session."""
        session = self.session
        if session is None:
            return None
        try:
            info = session.info
            return len(list(info.routers_zid())) + len(list(info.peers_zid()))
        except Exception as exc:  # a session closing under us: unknown this second
            self.last_error = f"info: {exc}"
            return None

    def _shutdown_session(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        try:
            self._token_decl.undeclare()
            for q in self._queryables:
                q.undeclare()
            for p in self._pubs.values():
                p.undeclare()
            session.close()
        except Exception as exc:
            self.last_error = f"close: {exc}"

    # -- queries (Zenoh's threads: hand over quickly) ------------------------------------------
    def _on_status(self, query: Any) -> None:
        try:
            status = self.status_provider() if self.status_provider is not None else {}
            status = {
                "rig": self.rig_id,
                **status,
                "uptime_s": round(time.monotonic() - self._started, 3),
                "tick": self.last_tick,
                "stats": self.last_stats,
            }
            query.reply(query.key_expr, json.dumps(jsonable(status)))
        except Exception as exc:
            self.counters["errors"] += 1
            self.last_error = f"status: {exc}"

    def _on_command_query(self, name: str, query: Any) -> None:
        # The tick is read here, on Zenoh's thread, as the query arrives: the reply's received_tick,
        # against which its tick (the one the command took effect on) is measured (docs/fleet.md).
        self._queries.append((name, query, self.last_tick))
        self._cmd_wake.set()

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            self._cmd_wake.wait(0.1)
            self._cmd_wake.clear()
            while self._queries:
                name, query, received = self._queries.popleft()
                try:
                    self._answer(name, query, received)
                except Exception as exc:  # no query may end the thread that answers e-stops
                    self.counters["errors"] += 1
                    self.last_error = f"command {name}: {type(exc).__name__}"
                    self._reply(query, {"ok": False, "reason": "internal error answering the query"})
        while self._queries:
            _, query, _ = self._queries.popleft()
            self._reply(query, {"ok": False, "reason": "the daemon is stopping"})

    def _answer(self, name: str, query: Any, received_tick: int | None = None) -> None:
        """Check, apply and answer one command query; ``received_tick`` is the last tick the loop
        had finished when it arrived (None before the first), quoted in an accepted command's reply."""
        refusal = self._check(name, query)
        nonce = self._signed_nonce
        if refusal is not None:
            self.counters["commands_refused"] += 1
            self._refused_event(name, refusal)
            self._reply(query, {"ok": False, "reason": refusal}, nonce)
            return
        on = self._last_body.get("on", True)
        cmd = self.inbox.submit(name, bool(on), source="zenoh")
        self.counters["commands_accepted"] += 1
        result = cmd.result_within(COMMAND_TIMEOUT_S)
        if result is None:
            reason = f"not applied within {COMMAND_TIMEOUT_S} s (loop stopped?)"
            self._reply(query, {"ok": False, "reason": reason}, nonce)
            return
        self._reply(query, {"command": name, **result, "received_tick": received_tick}, nonce)

    def _refused_event(self, name: str, reason: str) -> None:
        """At most :data:`REFUSED_EVENTS_PER_S` ``command_refused`` events per second; the ones left
        out are counted in the next one's ``suppressed`` (a flood of bad queries must not flood the
        event stream or the queue)."""
        now = time.monotonic()
        if now - self._refused_window_s >= 1.0:
            self._refused_window_s, self._refused_in_window = now, 0
        if self._refused_in_window >= REFUSED_EVENTS_PER_S:
            self._refused_suppressed += 1
            return
        self._refused_in_window += 1
        detail: dict[str, Any] = {"command": name, "reason": reason}
        if self._refused_suppressed:
            detail["suppressed"] = self._refused_suppressed
            self._refused_suppressed = 0
        self.publish("event", {"t": now, "kind": "command_refused", "detail": detail})

    def _command_thread(self) -> threading.Thread:
        """A new (not started) thread that answers command queries."""
        return threading.Thread(target=self._serve_commands, name=f"commands-{self.rig_id}", daemon=True)

    def commands_alive(self) -> bool:
        """True while the thread that answers command queries runs (or was never started)."""
        return self._cmd_thread.is_alive() or not self._cmd_started

    def _supervise_commands(self) -> None:
        """Restart the command thread if it ever died (reported as an event and counted)."""
        if self._cmd_started and not self._stop.is_set() and not self._cmd_thread.is_alive():
            self.counters["command_thread_restarts"] += 1
            self.last_error = "the command thread died: restarted"
            self.publish("event", {"t": time.monotonic(), "kind": "command_thread_restarted", "detail": {}})
            self._cmd_thread = self._command_thread()
            self._cmd_thread.start()

    def _check(self, name: str, query: Any) -> str | None:
        """None if the query is a fresh command signed with the rig's token (hil.telemetry.command_auth),
        else the reason. Sets ``_signed_nonce`` once the signature checked out, so that even a
        refusal of a signed query (stale, replayed) is answered with the daemon's MAC."""
        self._last_body = {}
        self._signed_nonce = None
        if self._verifier is None:
            return "commands are disabled: no telemetry.token_file in the rig config"
        payload = query.payload
        if payload is None:
            return "no payload: send a signed command (docs/security.md)"
        raw = payload.to_bytes()
        if len(raw) > MAX_COMMAND_BYTES:
            return f"payload larger than {MAX_COMMAND_BYTES} bytes"
        try:
            body = json.loads(raw)
        except (ValueError, UnicodeDecodeError, RecursionError):
            return "payload is not JSON"
        if not isinstance(body, dict):
            return "payload must be a JSON object"
        if "token" in body:
            return "a bare token is refused: it could be captured and replayed; sign the command"
        refusal = self._verifier.check(name, body)
        if refusal is None or refusal.startswith(("stale", "replayed", "signed for")):
            self._signed_nonce = body["nonce"]
        if refusal is not None:
            return refusal
        self._last_body = body
        return None

    def _reply(self, query: Any, payload: dict[str, Any], nonce: str | None = None) -> None:
        try:
            body = jsonable(payload)
            if nonce is not None and self._verifier is not None:
                body = self._verifier.sign_reply(nonce, body)
            query.reply(query.key_expr, json.dumps(body))
        except Exception as exc:
            self.counters["errors"] += 1
            self.last_error = f"reply: {exc}"
        finally:
            drop = getattr(query, "drop", None)
            if drop is not None:
                drop()


def _derived_listen(mode: str, rig_id: str) -> tuple[str, ...]:
    from hil.config.ports import ZENOH_BASE, derived_slot

    return (f"tcp/127.0.0.1:{ZENOH_BASE + derived_slot(rig_id)}",) if mode == "peer" else ()


def _percentiles(sorted_values: list[float]) -> dict[str, float | None]:
    """p50/p99/max of sorted samples (nearest rank), us; None when there are none."""
    n = len(sorted_values)
    if n == 0:
        return {"p50": None, "p99": None, "max": None}

    def rank(p: float) -> float:
        return round(sorted_values[min(n - 1, max(0, math.ceil(n * p / 100.0) - 1))], 1)

    return {"p50": rank(50), "p99": rank(99), "max": round(sorted_values[-1], 1)}


def token_from_config(config: Any, rig_id: str | None = None) -> str | None:
    """The token named by ``[telemetry] token_file`` (None when the config names none), with
    ``{rig_id}`` in the path replaced by ``rig_id`` (each rig its own file from one template).

    Raises:
        ConfigError: as :func:`read_token`.
    """
    path = token_path(config, rig_id)
    return None if path is None else read_token(path)


def token_path(config: Any, rig_id: str | None = None) -> str | None:
    """The file ``[telemetry] token_file`` names for this rig (``{rig_id}`` and ``~`` expanded), or
    None when the config names none."""
    path = config.token_file
    if path is None:
        return None
    if rig_id is not None:
        path = path.replace("{rig_id}", rig_id)
    return os.path.expanduser(path)
