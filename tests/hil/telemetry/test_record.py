"""hil record: schemas, the MCAP sink, the recorder's queue, and end to end over real Zenoh on loopback.

The end-to-end tests run ``python -m hil.telemetry.record`` as a subprocess against a peer session of this
process that listens on a free loopback port (no multicast scouting), publishing the payloads of docs/icd.md.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from support import free_port

from hil.telemetry import record
from hil.telemetry.mcap_schema import (
    LOG_LEVELS,
    SCHEMAS,
    alive_payload,
    event_as_log,
    schema_kind,
    telemetry_schema,
)
from hil.telemetry.record import McapSink, Recorder

ROOT = Path(__file__).resolve().parents[3]
RIG = "rig-a"
TIMEOUT_S = 15.0

TELEMETRY = {
    "t": 1.25,
    "tick": 25,
    "ball_position_m": 0.012,
    "beam_angle_rad": None,
    "left_contact": 1.0,
    "filtered": {"ball_position_m": 0.011, "ball_velocity_m_s": -0.2},
    "action": 0.5,
    "command": 0.4,
    "reward": -1.0,
    "failure": False,
    "safety": ["stale"],
    "lateness_us": 35.5,
    "mode": "active",
}
EPISODE = {"index": 3, "ticks": 812, "return": -1.0, "cause": "ball_at_end"}
EVENT = {"t": 2.5, "kind": "mode", "detail": {"mode": "estop", "previous": "active", "trips": ["estop"]}}
EVENT_LOG = {
    "timestamp": {"sec": 2, "nsec": 500_000_000},
    "level": 3,  # WARNING: a mode change to estop
    "message": 'mode: mode=estop, previous=active, trips=["estop"]',
    "name": RIG,
    "file": "",
    "line": 0,
    "kind": "mode",
    "detail": EVENT["detail"],
}
PERCENTILES = {"p50": 12.0, "p99": 80.5, "max": 140.0}
STATS = {
    "t": 3.0,
    "ticks": 60,
    "tick_rate_hz": 20.0,
    "failures": 2,
    "longest_run_ticks": 40,
    "mode": "active",
    "loop": {
        "lateness_us": PERCENTILES,
        "compute_us": {"p50": 100.0, "p99": 220.0, "max": None},
        "overruns": 0,
    },
    "frames_rejected": 1,
    "learner": {"alpha": 0.5},
    "telemetry": {"queued": 0, "published": 60, "dropped": 0},
}
STATUS = {
    "rig": RIG,
    "mode": "active",
    "config_digest": "abc123",
    "uptime_s": 4.5,
    "stats": STATS,
    "sensors": [{"name": "ball_position_m", "unit": "m"}, {"name": "beam_angle_rad", "unit": "rad"}],
    "state": [{"name": "ball_position_m", "unit": "m"}, {"name": "ball_velocity_m_s", "unit": "m/s"}],
}
EXAMPLES = {
    "telemetry": TELEMETRY,
    "episode": EPISODE,
    "event": EVENT_LOG,
    "stats": STATS,
    "status": STATUS,
    "alive": {"alive": True},
}

_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def violations(schema: dict[str, Any], value: Any, where: str = "$") -> list[str]:
    """The subset of JSON Schema our schemas use: type (one or a list), enum, const, oneOf, minimum,
    maximum, properties, additionalProperties, required, items."""
    found: list[str] = []
    types = schema.get("type")
    if types is not None:
        names = [types] if isinstance(types, str) else types
        if not any(_TYPES[name](value) for name in names):
            return [f"{where}: {value!r} is not {types}"]
    if "enum" in schema and value not in schema["enum"]:
        found.append(f"{where}: {value!r} not in {schema['enum']}")
    if "const" in schema and value != schema["const"]:
        found.append(f"{where}: {value!r} is not {schema['const']!r}")
    if "oneOf" in schema and sum(not violations(sub, value) for sub in schema["oneOf"]) != 1:
        found.append(f"{where}: {value!r} matches not exactly one of oneOf")
    if "minimum" in schema and isinstance(value, int | float) and value < schema["minimum"]:
        found.append(f"{where}: {value!r} < {schema['minimum']}")
    if "maximum" in schema and isinstance(value, int | float) and value > schema["maximum"]:
        found.append(f"{where}: {value!r} > {schema['maximum']}")
    if isinstance(value, dict):
        found += [f"{where}: missing {k!r}" for k in schema.get("required", []) if k not in value]
        properties = schema.get("properties", {})
        for key, item in value.items():
            sub = properties.get(key, schema.get("additionalProperties", True))
            if isinstance(sub, dict):
                found += violations(sub, item, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            found += violations(schema["items"], item, f"{where}[{i}]")
    return found


def check_schema_shape(schema: dict[str, Any], where: str = "$") -> None:
    """Structural validity of a JSON Schema in the subset we use (no jsonschema package needed)."""
    types = schema.get("type")
    names = [types] if isinstance(types, str) else types or []
    assert all(name in _TYPES for name in names), f"{where}: bad type {types}"
    if "properties" in schema:
        assert isinstance(schema["properties"], dict), where
        for key, sub in schema["properties"].items():
            check_schema_shape(sub, f"{where}.{key}")
    if "required" in schema:
        assert set(schema["required"]) <= set(schema.get("properties", {})), (
            f"{where}: required not in properties"
        )
    if "items" in schema:
        check_schema_shape(schema["items"], f"{where}[]")
    if isinstance(schema.get("additionalProperties"), dict):
        check_schema_shape(schema["additionalProperties"], f"{where}.*")
    for i, sub in enumerate(schema.get("oneOf", [])):
        check_schema_shape(sub, f"{where}|{i}")


# -- schemas -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(SCHEMAS))
def test_schema_is_a_json_schema_object_with_required_keys(kind: str) -> None:
    schema = SCHEMAS[kind]
    assert schema["type"] == "object"
    assert schema["properties"] and schema["required"]
    check_schema_shape(schema)
    json.loads(json.dumps(schema))  # serialisable as it is written into the MCAP file
    try:
        import jsonschema
    except ImportError:
        return
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("kind", sorted(SCHEMAS))
def test_spec_payload_examples_validate(kind: str) -> None:
    assert violations(SCHEMAS[kind], EXAMPLES[kind]) == []


def test_schemas_reject_missing_keys_and_wrong_types() -> None:
    missing = {k: v for k, v in TELEMETRY.items() if k != "command"}
    assert violations(SCHEMAS["telemetry"], missing) == ["$: missing 'command'"]
    assert violations(SCHEMAS["telemetry"], {**TELEMETRY, "mode": "sleeping"})
    assert violations(SCHEMAS["telemetry"], {**TELEMETRY, "tick": 2.5})
    assert violations(SCHEMAS["telemetry"], {**TELEMETRY, "ball_position_m": "12 mm"})  # a sensor: a number
    assert violations(SCHEMAS["telemetry"], {**TELEMETRY, "filtered": {"x": [1.0]}})
    assert violations(SCHEMAS["event"], {**EVENT_LOG, "level": 7})
    assert violations(SCHEMAS["event"], {**EVENT_LOG, "timestamp": {"sec": 1, "nsec": 10**9}})
    assert violations(SCHEMAS["episode"], {**EPISODE, "ticks": "812"})
    assert violations(SCHEMAS["status"], {**STATUS, "stats": None}) == []
    assert violations(SCHEMAS["stats"], {**STATS, "loop": {"overruns": 0}})


def test_a_telemetry_channel_schema_names_the_sensors_of_its_first_tick() -> None:
    schema = telemetry_schema(TELEMETRY)
    check_schema_shape(schema)
    properties = schema["properties"]
    assert {"ball_position_m", "beam_angle_rad", "left_contact"} <= set(properties)
    assert properties["ball_position_m"]["type"] == ["number", "null"]
    assert set(properties["filtered"]["properties"]) == {"ball_position_m", "ball_velocity_m_s"}
    assert violations(schema, TELEMETRY) == []
    # A later tick with other sensors (the daemon restarted with another config) still validates.
    assert violations(schema, {**TELEMETRY, "force_mN": 12.0, "filtered": {"force_mN": 11.0}}) == []
    assert telemetry_schema("not a tick") == SCHEMAS["telemetry"]


def test_events_become_foxglove_logs_with_the_rig_time() -> None:
    assert event_as_log(RIG, EVENT, 0) == EVENT_LOG
    assert violations(SCHEMAS["event"], EVENT_LOG) == []
    assert SCHEMAS["event"]["title"] == "foxglove.Log"
    assert set(SCHEMAS["event"]["required"]) == {"timestamp", "level", "message", "name", "file", "line"}
    levels = {
        kind: LOG_LEVELS[event_as_log(RIG, {"t": 1.0, "kind": kind, "detail": detail}, 0)["level"]]
        for kind, detail in (
            ("fault", {"reason": "recovery timeout"}),
            ("command_refused", {"command": "estop", "reason": "stale"}),
            ("checkpoint", {"reason": "periodic"}),
            ("mode", {"mode": "active", "previous": "inactive"}),
        )
    }
    assert levels == {"fault": "ERROR", "command_refused": "WARNING", "checkpoint": "INFO", "mode": "INFO"}
    bare = event_as_log(RIG, {"kind": "recovered"}, 7_000_000_123)  # no t: the receive time
    assert bare["timestamp"] == {"sec": 7, "nsec": 123} and bare["message"] == "recovered"
    assert "detail" not in bare


def test_schema_kind_by_key() -> None:
    assert schema_kind(f"hil/{RIG}/telemetry") == "telemetry"
    assert schema_kind(f"hil/{RIG}/alive") == "alive"
    assert schema_kind(f"hil/{RIG}/cmd/estop") is None
    assert schema_kind(f"hil/{RIG}/other") is None
    assert schema_kind("other/x/telemetry") is None
    assert json.loads(alive_payload(False)) == {"alive": False}


# -- the sink ------------------------------------------------------------------------------------------


def test_sink_writes_channels_per_key_schemas_and_times() -> None:
    buf = io.BytesIO()
    sink = McapSink(buf)
    sink.write(f"hil/{RIG}/telemetry", json.dumps(TELEMETRY).encode(), 1_000, 900)
    sink.write(f"hil/{RIG}/telemetry", json.dumps({**TELEMETRY, "reward": math.nan}).encode(), 2_000)
    sink.write(f"hil/{RIG}/episode", json.dumps(EPISODE).encode(), 3_000, 2_900)
    sink.write(f"hil/{RIG}/custom", b'{"x": 1}', 4_000)
    sink.write(f"hil/{RIG}/custom", b"\xff\x00 not json", 5_000)
    sink.write_alive(f"hil/{RIG}/alive", True, 6_000)
    sink.write(f"hil/{RIG}/event", json.dumps(EVENT).encode(), 7_000)
    sink.write(f"hil/{RIG}/event", b"[1, 2]", 8_000)  # JSON but no event: written as it came
    sink.finish({"note": "unit"})
    assert sink.counts == {
        f"hil/{RIG}/telemetry": 2,
        f"hil/{RIG}/episode": 1,
        f"hil/{RIG}/custom": 2,
        f"hil/{RIG}/alive": 1,
        f"hil/{RIG}/event": 2,
    }
    assert sink.not_json == {f"hil/{RIG}/custom": 1}
    assert sink.repaired == {f"hil/{RIG}/telemetry": 1}
    with pytest.raises(RuntimeError):
        sink.write(f"hil/{RIG}/episode", b"{}", 9_000)

    buf.seek(0)
    reader = make_reader(buf)
    summary = reader.get_summary()
    assert summary is not None
    by_topic: dict[tuple[str, str], Any] = {
        (c.topic, c.message_encoding): c for c in summary.channels.values()
    }
    assert set(by_topic) == {
        (f"hil/{RIG}/telemetry", "json"),
        (f"hil/{RIG}/episode", "json"),
        (f"hil/{RIG}/custom", "json"),
        (f"hil/{RIG}/custom", "application/octet-stream"),
        (f"hil/{RIG}/alive", "json"),
        (f"hil/{RIG}/event", "json"),
    }
    assert by_topic[(f"hil/{RIG}/custom", "json")].schema_id == 0
    assert by_topic[(f"hil/{RIG}/custom", "application/octet-stream")].schema_id == 0
    telemetry_schema_record = summary.schemas[by_topic[(f"hil/{RIG}/telemetry", "json")].schema_id]
    assert telemetry_schema_record.encoding == "jsonschema"
    assert json.loads(telemetry_schema_record.data) == telemetry_schema(TELEMETRY)
    event_schema = summary.schemas[by_topic[(f"hil/{RIG}/event", "json")].schema_id]
    assert event_schema.name == "foxglove.Log" and json.loads(event_schema.data) == SCHEMAS["event"]
    messages = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in reader.iter_messages()]
    # publish_time is the rig's time: the payload's t (1.25 s) over the Zenoh timestamp (900 ns)
    assert messages[0] == (f"hil/{RIG}/telemetry", 1_000, 1_250_000_000, json.dumps(TELEMETRY).encode())
    assert messages[1][1:3] == (2_000, 1_250_000_000)
    assert json.loads(messages[1][3])["reward"] is None  # NaN is not JSON: written as null
    assert messages[2][1:3] == (3_000, 2_900)  # no t: the Zenoh timestamp
    assert messages[4][3] == b"\xff\x00 not json"
    assert messages[5][1:3] == (6_000, 6_000)  # neither: the receive time
    assert messages[6][1:3] == (7_000, 2_500_000_000) and json.loads(messages[6][3]) == EVENT_LOG
    assert json.loads(messages[7][3]) == [1, 2]
    assert [m.metadata for m in reader.iter_metadata()] == [{"note": "unit"}]


# -- the recorder's queue and file handling, without Zenoh ---------------------------------------------


def test_recorder_counts_drops_when_the_queue_is_full_and_renames_the_part_file(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "rec.mcap"
    recorder = Recorder(out, queue_size=2)
    key = f"hil/{RIG}/episode"
    # before start() nothing drains the queue, so the third offer finds it full
    assert recorder.offer((key, json.dumps(EPISODE).encode(), 1, None, None))
    assert recorder.offer((f"hil/{RIG}/alive", b"", 2, None, True))
    assert not recorder.offer((key, b"{}", 3, None, None))
    recorder.start()
    assert recorder.part.exists() and not out.exists()
    summary = recorder.close()
    assert summary.error is None and summary.path == out
    assert out.exists() and not recorder.part.exists()
    assert summary.counts == {key: 1, f"hil/{RIG}/alive": 1}
    assert summary.dropped == {key: 1}
    assert not recorder.offer((key, b"{}", 4, None, None))  # closed: nothing more is accepted
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert [json.loads(m.data) for _, _, m in reader.iter_messages()] == [EPISODE, {"alive": True}]
        meta = next(iter(reader.iter_metadata())).metadata
    assert meta["dropped"] == "1" and meta["messages"] == "2"


def test_recorder_reports_a_write_error_and_keeps_the_part_file(tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    recorder = Recorder(out)
    recorder.start()
    assert recorder._file is not None
    recorder._file.close()  # the writer's next write fails like a vanished disk would
    recorder.offer((f"hil/{RIG}/episode", json.dumps(EPISODE).encode(), 1, None, None))
    summary = recorder.close()
    assert summary.error is not None
    assert summary.path == recorder.part and not out.exists()


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    record.add_arguments(parser)
    return parser.parse_args(argv)


def test_bad_endpoint_or_key_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert record.run(_args("--connect", "nonsense", "--out", str(tmp_path / "a.mcap"))) == 2
    assert "bad Zenoh endpoint" in capsys.readouterr().err
    assert record.run(_args("--keys", "hil/**/", "--out", str(tmp_path / "a.mcap"))) == 2
    assert "Invalid Key Expr" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_unreachable_router_is_a_runtime_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _args(
        "--connect", f"tcp/127.0.0.1:{free_port()}", "--mode", "client", "--out", str(tmp_path / "a.mcap")
    )
    assert record.run(args) == 1
    assert "cannot open a Zenoh session" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_silence_problem_names_what_to_check() -> None:
    nobody = record.silence_problem(0, False, ["tcp/127.0.0.1:7447"], "hil/**")
    assert nobody is not None and "tcp/127.0.0.1:7447" in nobody and "router" in nobody
    assert "endpoint" in nobody and "\n" not in nobody
    quiet = record.silence_problem(1, False, ["tcp/127.0.0.1:7447"], "hil/**")
    assert quiet is not None and "nothing received on 'hil/**'" in quiet and "router" in quiet
    assert record.silence_problem(1, True, ["tcp/127.0.0.1:7447"], "hil/**") is None
    assert "scouting" in (record.silence_problem(0, False, [], "hil/**") or "")


# -- end to end over Zenoh ------------------------------------------------------------------------------


@pytest.fixture
def daemon() -> Iterator[tuple[int, Any]]:
    """A peer session listening on a free loopback port, standing in for the daemon."""
    import zenoh

    port = free_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    try:
        yield port, session
    finally:
        session.close()


class StderrWatch:
    """Reads a subprocess's stderr without threads, waiting for lines with a deadline."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stderr is not None
        self._fd = proc.stderr.fileno()
        os.set_blocking(self._fd, False)
        self.text = ""

    def _pump(self, timeout_s: float) -> bool:
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        if not ready:
            return True
        chunk = os.read(self._fd, 65536)
        self.text += chunk.decode(errors="replace")
        return bool(chunk)

    def wait_for(self, predicate: Callable[[str], bool], timeout_s: float = TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate(self.text):
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"timed out; recorder stderr so far:\n{self.text}"
            if not self._pump(min(remaining, 0.2)):
                assert predicate(self.text), f"recorder ended; stderr:\n{self.text}"

    def drain(self, timeout_s: float = TIMEOUT_S) -> str:
        """Everything the process wrote, up to EOF (call after it ended)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._pump(0.2):
            pass
        return self.text


def progress_counts(text: str) -> dict[str, int]:
    """Per-key counts of the recorder's last progress line."""
    lines = [line for line in text.splitlines() if re.search(r"messages \(", line)]
    if not lines:
        return {}
    inner = re.search(r"messages \((.*)\), \d+ dropped", lines[-1])
    assert inner is not None, lines[-1]
    if inner.group(1) == "none yet":
        return {}
    return {key: int(n) for key, n in (item.rsplit(" ", 1) for item in inner.group(1).split(", "))}


def start_recorder(port: int, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    command = [
        sys.executable,
        "-m",
        "hil.telemetry.record",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--out",
        str(out),
    ]
    return subprocess.Popen(
        [*command, "--progress", "0.1", *extra], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)  # polling interval of a bounded wait, not a fixed delay


def declare_publishers(session: Any) -> dict[str, Any]:
    import zenoh

    return {
        kind: session.declare_publisher(
            f"hil/{RIG}/{kind}",
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,  # the test must not lose a sample
        )
        for kind in ("telemetry", "episode", "event", "stats")
    }


def read_mcap(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    return summary, messages


@pytest.fixture
def killer() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Subprocesses to kill if a test fails before they end."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=TIMEOUT_S)
        if proc.stderr is not None:
            proc.stderr.close()


def test_record_end_to_end(
    daemon: tuple[int, Any], tmp_path: Path, killer: list[subprocess.Popen[bytes]]
) -> None:
    port, session = daemon
    out = tmp_path / "run.mcap"
    token = session.liveliness().declare_token(f"hil/{RIG}/alive")
    queryable = session.declare_queryable(
        f"hil/{RIG}/status", lambda query: query.reply(f"hil/{RIG}/status", json.dumps(STATUS))
    )
    publishers = declare_publishers(session)
    started_ns = time.time_ns()
    proc = start_recorder(port, out, "--duration", "4")
    killer.append(proc)
    watch = StderrWatch(proc)
    wait_until(
        lambda: all(p.matching_status.matching for p in publishers.values()), "the recorder to subscribe"
    )

    sent: dict[str, list[dict[str, Any]]] = {kind: [] for kind in publishers}
    stamps: dict[tuple[str, int], int] = {}
    for i in range(40):
        payload = {
            **TELEMETRY,
            "tick": i,
            "t": i * 0.05,
            "ball_position_m": i * 0.001,
            "beam_angle_rad": None if i % 7 == 0 else 0.01,
        }
        if i % 2:  # half carry a Zenoh timestamp: the payload's t still wins as the MCAP publish_time
            stamp = session.new_timestamp()
            publishers["telemetry"].put(json.dumps(payload), timestamp=stamp)
            stamps[("telemetry", i)] = int(stamp.get_time_as_ntp64().as_nanos())
        else:
            publishers["telemetry"].put(json.dumps(payload))
        sent["telemetry"].append(payload)
    for kind, base, n in (("episode", EPISODE, 3), ("event", EVENT, 2), ("stats", STATS, 2)):
        for i in range(n):
            payload = {**base, "index": i} if kind == "episode" else {**base, "t": float(i)}
            publishers[kind].put(json.dumps(payload))
            sent[kind].append(payload)
    session.put(f"hil/{RIG}/extra/thing", json.dumps({"x": 1}))  # a key of no known kind

    expected = {f"hil/{RIG}/{kind}": len(payloads) for kind, payloads in sent.items()}
    expected.update({f"hil/{RIG}/status": 1, f"hil/{RIG}/alive": 1, f"hil/{RIG}/extra/thing": 1})
    watch.wait_for(lambda text: progress_counts(text) == expected)
    token.undeclare()  # the daemon goes: recorded as {"alive": false}
    expected[f"hil/{RIG}/alive"] = 2
    watch.wait_for(lambda text: progress_counts(text) == expected)
    assert proc.wait(timeout=TIMEOUT_S) == 0, watch.drain()
    stderr = watch.drain()
    finished_ns = time.time_ns()
    assert f"wrote {out}: {sum(expected.values())} messages on {len(expected)} keys" in stderr
    assert "0 dropped" in stderr
    assert not out.with_name(out.name + ".part").exists()
    for p in publishers.values():
        p.undeclare()
    queryable.undeclare()

    summary, messages = read_mcap(out)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == sum(expected.values())
    topics = sorted(c.topic for c in summary.channels.values())
    assert topics == sorted(expected)  # one channel per key
    for channel in summary.channels.values():
        assert channel.message_encoding == "json"
        kind = schema_kind(channel.topic)
        if kind is None:
            assert channel.schema_id == 0
            continue
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema" and schema.name == SCHEMAS[kind]["title"]
        decoded = json.loads(schema.data)
        check_schema_shape(decoded)
        assert decoded["type"] == "object" and decoded["required"]

    received: dict[str, list[dict[str, Any]]] = {}
    for schema, channel, message in messages:
        payload = json.loads(message.data)
        received.setdefault(channel.topic, []).append(payload)
        assert started_ns <= message.log_time <= finished_ns
        if schema is not None:
            assert violations(json.loads(schema.data), payload) == [], (channel.topic, payload)
        kind = schema_kind(channel.topic)
        if kind == "telemetry":
            assert message.publish_time == round(payload["t"] * 1e9)  # the rig's time, not Zenoh's
            assert message.publish_time != stamps.get((kind, payload["tick"]))
        elif kind in ("stats", "event"):
            assert message.publish_time in (0, 1_000_000_000)  # their t: 0.0 and 1.0 s
        else:
            assert message.publish_time == message.log_time
    for kind, payloads in sent.items():
        if kind == "event":
            payloads = [event_as_log(RIG, p, 0) for p in payloads]
        assert received[f"hil/{RIG}/{kind}"] == payloads
    assert received[f"hil/{RIG}/alive"] == [{"alive": True}, {"alive": False}]
    assert received[f"hil/{RIG}/status"] == [STATUS]
    assert received[f"hil/{RIG}/extra/thing"] == [{"x": 1}]


def test_sigterm_mid_run_leaves_a_complete_mcap(
    daemon: tuple[int, Any], tmp_path: Path, killer: list[subprocess.Popen[bytes]]
) -> None:
    port, session = daemon
    out = tmp_path / "term.mcap"
    publishers = declare_publishers(session)
    proc = start_recorder(port, out)  # no --duration: only the signal ends it
    killer.append(proc)
    watch = StderrWatch(proc)
    wait_until(lambda: publishers["telemetry"].matching_status.matching, "the recorder to subscribe")
    for i in range(200):
        publishers["telemetry"].put(json.dumps({**TELEMETRY, "tick": i}))
    key = f"hil/{RIG}/telemetry"
    watch.wait_for(lambda text: progress_counts(text).get(key) == 200)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=TIMEOUT_S) == 0, watch.drain()
    assert f"wrote {out}: 200 messages" in watch.drain()
    for p in publishers.values():
        p.undeclare()

    summary, messages = read_mcap(out)
    assert summary is not None  # finish() ran: summary and footer are there
    assert summary.statistics is not None and summary.statistics.message_count == 200
    assert [json.loads(m.data)["tick"] for _, _, m in messages] == list(range(200))
    assert not out.with_name(out.name + ".part").exists()


def test_a_recorder_that_reaches_nobody_or_hears_nothing_says_what_to_check_once(
    daemon: tuple[int, Any], tmp_path: Path, killer: list[subprocess.Popen[bytes]]
) -> None:
    """Two recorders with real Zenoh sessions on loopback: one pointed at a port where nothing listens,
    one at a peer that publishes nothing. Each prints one warning line within a bounded wait, and goes
    on recording (it exits 0 with a valid, empty MCAP)."""
    port, _session = daemon
    nowhere = start_recorder(free_port(), tmp_path / "nowhere.mcap", "--duration", "30")
    silent = start_recorder(port, tmp_path / "silent.mcap", "--duration", "30")
    killer.extend((nowhere, silent))
    watches = {"nowhere": StderrWatch(nowhere), "silent": StderrWatch(silent)}
    bound = record.SILENCE_WARN_S + TIMEOUT_S
    for watch in watches.values():
        watch.wait_for(lambda text: "hil record: warning:" in text, timeout_s=bound)
    for proc in (nowhere, silent):
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=TIMEOUT_S) == 0
    texts = {name: watch.drain() for name, watch in watches.items()}
    for name, text in texts.items():
        warnings = [line for line in text.splitlines() if line.startswith("hil record: warning:")]
        assert len(warnings) == 1, text
        assert "router" in warnings[0] and "Traceback" not in text, text
        assert (tmp_path / f"{name}.mcap").exists()
    assert "no Zenoh peer or router reached" in texts["nowhere"] and "check the endpoint" in texts["nowhere"]
    assert "nothing received" in texts["silent"] and f"tcp/127.0.0.1:{port}" in texts["silent"]
