"""``hil monitor``: the state model on its own, then the real thing against a real ``hil router``."""

from __future__ import annotations

import argparse
import io
import json
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh
from rich.console import Console
from support import free_port

from hil.telemetry import monitor
from hil.telemetry.monitor import MonitorState, decode_payload, parse_key

ROOT = Path(__file__).resolve().parents[3]


class FakeWall:
    """A wall clock the test moves by hand (s, time.time() scale)."""

    def __init__(self, t: float = 1_700_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def telemetry(tick: int, t: float, **over: Any) -> bytes:
    msg = {
        "t": t,
        "tick": tick,
        "ball_position_m": 0.1,
        "beam_angle_rad": None,
        "filtered": {"ball_position_m": 0.1, "ball_velocity_m_s": 0.0},
        "action": 0.5,
        "command": 0.5,
        "reward": 0.0,
        "failure": False,
        "safety": [],
        "lateness_us": 12.0,
        "mode": "active",
    }
    msg.update(over)
    return json.dumps(msg).encode()


def stats(**over: Any) -> bytes:
    msg = {
        "t": 10.0,
        "ticks": 2000,
        "tick_rate_hz": 200.0,
        "failures": 7,
        "longest_run_ticks": 900,
        "mode": "active",
        "loop": {
            "lateness_us": {"p50": 10.0, "p99": 85.0, "max": 300.0},
            "compute_us": {"p50": 30.0, "p99": 60.0, "max": 90.0},
            "overruns": 0,
        },
        "frames_rejected": 0,
        "learner": {},
        "telemetry": {"queued": 0, "published": 2000, "dropped": 0},
    }
    msg.update(over)
    return json.dumps(msg).encode()


def text_of(state: MonitorState, caption: str | None = None) -> str:
    out = io.StringIO()
    Console(file=out, width=240, color_system=None).print(state.render(caption))
    return out.getvalue()


# ----------------------------------------------------------------------------------------- state model


def test_parse_key_and_decode_payload() -> None:
    assert parse_key("hil/rigA/telemetry") == ("rigA", "telemetry")
    assert parse_key("hil/rigA/cmd/estop") is None
    assert parse_key("other/rigA/telemetry") is None
    assert parse_key("hil//telemetry") is None
    assert decode_payload(b'{"a": 1}') == {"a": 1}
    for bad in (b"{nope", b"[1, 2]", b"\xff\xfe", b""):
        with pytest.raises(monitor.PayloadError):
            decode_payload(bad)


def test_rigs_appear_and_vanish_with_the_time() -> None:
    wall = FakeWall()
    state = MonitorState(wall_clock=wall)
    assert state.on_liveliness("hil/rigA/alive", True) == {
        "key": "hil/rigA/alive",
        "rig": "rigA",
        "kind": "alive",
        "t": wall.t,
    }
    assert state.rows["rigA"].alive is True
    assert "alive " + time.strftime("%H:%M:%S", time.localtime(wall.t)) in text_of(state)

    wall.t += 65.0
    record = state.on_liveliness("hil/rigA/alive", False)
    assert record is not None and record["kind"] == "gone" and record["t"] == wall.t
    row = state.rows["rigA"]
    assert row.alive is False and row.gone_at == wall.t
    assert "gone " + time.strftime("%H:%M:%S", time.localtime(wall.t)) in text_of(state)

    # The daemon restarts: the same row comes back alive.
    wall.t += 5.0
    state.on_liveliness("hil/rigA/alive", True)
    assert row.alive is True and row.gone_at is None and row.alive_since == wall.t
    # The same token reported twice (history racing a live update) keeps its "since".
    wall.t += 1.0
    state.on_liveliness("hil/rigA/alive", True)
    assert row.alive_since == wall.t - 1.0
    # Tokens that are not a rig's are ignored.
    assert state.on_liveliness("hil/rigA/cmd/estop", True) is None
    assert list(state.rows) == ["rigA"]


def test_telemetry_updates_the_row_and_estimates_rate_and_lateness() -> None:
    state = MonitorState(wall_clock=FakeWall())
    for i in range(301):  # 1.5 s of loop time at 200 Hz
        record = state.on_sample(
            "hil/rigA/telemetry", telemetry(i, i * 0.005, reward=-0.5 if i == 300 else 0.0, lateness_us=i)
        )
    assert record is not None
    assert record["kind"] == "telemetry" and record["rig"] == "rigA" and record["payload"]["tick"] == 300
    row = state.rows["rigA"]
    assert row.mode == "active" and row.reward == -0.5 and row.tick == 300
    rate, estimated = row.tick_rate_hz
    assert estimated and rate == pytest.approx(200.0)
    p99, estimated = row.lateness_p99_us
    assert estimated and p99 == pytest.approx(297.0)
    text = text_of(state)
    assert "~200.0" in text and "~297" in text and "no token" in text

    # A restarted rig (tick and loop clock back to 0) does not produce a negative rate.
    for i in range(5):
        state.on_sample("hil/rigA/telemetry", telemetry(i, i * 0.005))
    assert row.tick_rate_hz[0] == pytest.approx(200.0)


def test_safety_trips_are_shown_with_the_mode() -> None:
    state = MonitorState(wall_clock=FakeWall())
    state.on_sample("hil/rigA/telemetry", telemetry(1, 0.0, mode="fault", safety=["angle", "current"]))
    assert state.rows["rigA"].safety == ["angle", "current"]
    lines = text_of(state).splitlines()
    assert [line for line in lines if "fault" in line and "rigA" in line]
    for trip in ("angle", "current"):  # one a line, under the mode
        assert [line for line in lines if line.split() == [trip]], lines


def test_stats_take_precedence_over_estimates() -> None:
    state = MonitorState(wall_clock=FakeWall())
    state.on_sample("hil/rigA/telemetry", telemetry(0, 0.0))
    state.on_sample("hil/rigA/telemetry", telemetry(1, 0.01))
    state.on_sample("hil/rigA/stats", stats(mode="estop"))
    row = state.rows["rigA"]
    assert row.tick_rate_hz == (200.0, False)
    assert row.lateness_p99_us == (85.0, False)
    assert row.failures == 7 and row.longest_run_ticks == 900 and row.mode == "estop"
    text = text_of(state)
    assert " 200.0 " in text and " 85 " in text and "estop" in text

    state.on_sample("hil/rigA/stats", stats(loop={"lateness_us": {"p99": 900.0}, "overruns": 3}))
    assert " 900     3 " in text_of(state)  # lateness p99, then the overruns column


def test_episodes_and_events_fill_the_last_events_column() -> None:
    wall = FakeWall()
    state = MonitorState(wall_clock=wall, events_shown=3)
    state.on_sample(
        "hil/rigA/event", b'{"t": 1.0, "kind": "mode", "detail": {"from": "inactive", "to": "active"}}'
    )
    for i, ticks in enumerate((120, 450, 300)):
        wall.t += 1.0
        payload = {"index": i, "ticks": ticks, "return": -1.25 * i, "cause": "angle"}
        state.on_sample("hil/rigA/episode", json.dumps(payload).encode())
    row = state.rows["rigA"]
    # Without stats, failures and the longest run come from the episodes the monitor saw.
    assert row.failures == 3 and row.longest_run_ticks == 450
    assert len(row.events) == 3  # the mode event scrolled out
    assert row.events[-1].endswith("episode 2: 300 ticks, return -2.5 (angle)")
    text = text_of(state)
    assert "episode 1: 450 ticks" in text and '"to":"active"' not in text

    state.on_sample("hil/rigA/event", b'{"t": 2.0, "kind": "checkpoint", "detail": {"path": "x"}}')
    assert 'checkpoint {"path":"x"}' in row.events[-1]


def test_bad_payloads_are_counted_never_fatal() -> None:
    state = MonitorState(wall_clock=FakeWall())
    bad = [b"{not json", b"[1, 2, 3]", b"\xff\x00", b'"just a string"']
    for payload in bad:
        record = state.on_sample("hil/rigA/telemetry", payload)
        assert record is not None and record["payload"] is None and record["error"]
    # Wrong field types are ignored, not counted, and do not break rendering.
    record = state.on_sample("hil/rigA/stats", b'{"tick_rate_hz": "fast", "failures": true, "loop": 3}')
    assert record is not None and "error" not in record
    assert state.decode_errors == 4 and state.rows["rigA"].errors == 4 and state.messages == 5
    text = text_of(state)
    assert "4 bad msgs" in text and "4 undecodable" in text
    assert state.rows["rigA"].tick_rate_hz == (None, True)


def test_non_finite_numbers_come_out_as_strict_json() -> None:
    state = MonitorState(wall_clock=FakeWall())
    record = state.on_sample(
        "hil/rigA/telemetry",
        b'{"t": 0, "tick": 0, "ball_position_m": NaN, "filtered": {"ball_position_m": NaN},'
        b' "reward": Infinity}',
    )
    assert record is not None
    payload = record["payload"]
    assert payload["ball_position_m"] is None and payload["filtered"] == {"ball_position_m": None}
    assert payload["reward"] is None
    json.dumps(record, allow_nan=False)
    assert state.rows["rigA"].reward is None


def beam_and_gripper_state() -> MonitorState:
    """A monitor that has seen what the shipped beam and gripper rigs publish, at its widest: stats with
    overruns, lateness and tick counts of a long run, safety trips in the mode, estimated rates (a rig
    with no stats yet), bad messages, and events whose detail is longer than a line."""
    wall = FakeWall()
    state = MonitorState(wall_clock=wall)
    for rig in ("beam-sim", "gripper-sim"):
        state.on_liveliness(f"hil/{rig}/alive", True)
    state.on_sample("hil/beam-sim/telemetry", telemetry(1, 0.0, reward=-1.0))
    state.on_sample(
        "hil/beam-sim/stats",
        stats(
            tick_rate_hz=19.95,
            failures=12345,  # a rig that has learned for weeks ...
            longest_run_ticks=1234567,
            loop={"lateness_us": {"p99": 12345.6}, "overruns": 12345},  # ... on a loaded host
        ),
    )
    for i in range(3):
        payload = {"index": 1000 + i, "ticks": 12345, "return": -1.0, "cause": "right_end"}
        state.on_sample("hil/beam-sim/episode", json.dumps(payload).encode())
    change = {"tick": 98765432, "t": 31199.565427, "mode": "fault", "previous": "active",
              "trips": ["stale", "implausible"], "faults": ["frame_loss"], "frame_age_s": 0.2}  # fmt: skip
    event = {"t": 1.0, "kind": "mode", "detail": change}
    state.on_sample("hil/gripper-sim/event", json.dumps(event).encode())
    for i in range(200):  # no stats yet: estimated rate and lateness (~)
        state.on_sample(
            "hil/gripper-sim/telemetry",
            telemetry(i, i * 0.017, mode="fault", safety=["stale", "implausible", "slew"], reward=0.0381,
                      lateness_us=54321.0),
        )  # fmt: skip
    state.on_sample("hil/gripper-sim/telemetry", b"{not json")
    state.on_sample("hil/gripper-sim/episode", json.dumps({"index": 7, "ticks": 1583}).encode())
    return state


@pytest.mark.parametrize("rows", [("beam-sim",), ("gripper-sim",), ("beam-sim", "gripper-sim")])
def test_the_view_fits_80_columns(rows: tuple[str, ...]) -> None:
    """The widest line hil monitor prints for the beam and the gripper rig, at its natural width (a
    240-column console) is at most 80; an 80-column console shows the same lines, nothing wrapped."""
    full = beam_and_gripper_state()
    state = MonitorState(rows, wall_clock=FakeWall())
    state.rows.update({rig: full.rows[rig] for rig in rows})
    caption = "0 routers, 2 peers via tcp/127.0.0.1:7447, tcp/127.0.0.1:7448"
    wide = text_of(state, caption)
    widest = max(wide.splitlines(), key=len)
    assert len(widest) <= monitor.WIDTH, widest
    narrow = io.StringIO()
    Console(file=narrow, width=monitor.WIDTH, color_system=None).print(state.render(caption))
    assert narrow.getvalue() == wide
    for rig in rows:
        assert rig in wide
    assert ("1234567" in wide) == ("beam-sim" in rows)  # the beam's longest run is shown whole
    assert ("~58.8" in wide) == ("gripper-sim" in rows)  # the gripper's estimated rate


def test_rig_filter_shows_requested_rigs_and_ignores_others() -> None:
    state = MonitorState(["rigA"], wall_clock=FakeWall())
    assert "waiting" in text_of(state)
    assert state.on_sample("hil/rigB/telemetry", telemetry(0, 0.0)) is None
    assert state.on_liveliness("hil/rigB/alive", True) is None
    assert list(state.rows) == ["rigA"] and state.messages == 0


# --------------------------------------------------------------------------------------- Zenoh plumbing


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    monitor.add_arguments(parser)
    return parser.parse_args(argv)


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def router_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@contextmanager
def opened(conf: zenoh.Config) -> Iterator[zenoh.Session]:
    session = zenoh.open(conf)
    try:
        yield session
    finally:
        session.close()


class Lines:
    """Lines of a subprocess's stdout, read without threads: select with a deadline, never a fixed sleep."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self.proc = proc
        self.fd = proc.stdout.fileno()
        os.set_blocking(self.fd, False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.fd, selectors.EVENT_READ)
        self.buffer = b""
        self.lines: list[str] = []
        self.eof = False

    def poll(self, timeout_s: float) -> None:
        """Read whatever arrives within ``timeout_s`` (s) into :attr:`lines`."""
        if self.eof or not self.selector.select(timeout_s):
            return
        chunk = os.read(self.fd, 65536)
        if not chunk:
            self.eof = True
            return
        self.buffer += chunk
        *done, self.buffer = self.buffer.split(b"\n")
        self.lines.extend(line.decode() for line in done)

    def wait_for(
        self, predicate: Callable[[str], bool], timeout_s: float, action: Callable[[], None] = lambda: None
    ) -> str:
        """The first line (seen so far or later) matching ``predicate``; calls ``action`` between polls.

        Raises:
            AssertionError: no such line within ``timeout_s`` or the process closed its stdout first.
        """
        deadline = time.monotonic() + timeout_s
        checked = 0
        while True:
            for line in self.lines[checked:]:
                if predicate(line):
                    return line
            checked = len(self.lines)
            remaining = deadline - time.monotonic()
            assert remaining > 0 and not self.eof, (
                f"no matching line in {timeout_s} s; got {self.lines[-20:]}"
            )
            action()
            self.poll(min(remaining, 0.05))

    def close(self) -> None:
        self.selector.close()


def spawn(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def test_usage_errors_exit_2() -> None:
    assert monitor.run(parse(["--connect", "nonsense", "--duration", "1"])) == monitor.EXIT_USAGE
    assert monitor.run(parse(["--duration", "1", "rig/*"])) == monitor.EXIT_USAGE


def test_client_without_a_router_exits_1() -> None:
    args = parse(["--mode", "client", "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1"])
    assert monitor.run(args) == monitor.EXIT_ERROR


def test_table_view_in_process_sees_a_running_rig(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """run() itself, with the rich table: a rig declared before the monitor starts is found (history)."""
    monkeypatch.setenv("COLUMNS", "200")  # rich sizes a non-terminal console from COLUMNS
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with opened(router_config(endpoint)), opened(client_config(endpoint)) as rig:
        token = rig.liveliness().declare_token("hil/rig-in-proc/alive")
        try:
            code = monitor.run(parse(["--connect", endpoint, "--mode", "client", "--duration", "1"]))
        finally:
            token.undeclare()
    assert code == monitor.EXIT_OK
    out = capsys.readouterr().out
    assert "hil monitor" in out and "rig-in-proc" in out and "alive " in out


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_ends_the_monitor_cleanly(signum: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with opened(router_config(endpoint)), opened(client_config(endpoint)) as rig:
        token = rig.liveliness().declare_token("hil/rigS/alive")
        proc = spawn("hil.telemetry.monitor", "--connect", endpoint, "--mode", "client", "--json")
        out = Lines(proc)
        try:
            out.wait_for(lambda line: json.loads(line)["kind"] == "alive", 10.0)
            proc.send_signal(signum)
            assert proc.wait(timeout=10) == 0
            assert proc.stderr is not None and b"Traceback" not in proc.stderr.read()
        finally:
            token.undeclare()
            out.close()
            stop(proc)


def test_end_to_end_json_through_hil_router() -> None:
    """hil router and two hil monitor --json processes (one filtered to rigA) against a test publisher."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    readers: list[Lines] = []
    session: zenoh.Session | None = None
    try:
        router = spawn("hil.telemetry.router", "--listen", endpoint)
        procs.append(router)
        router_out = Lines(router)
        readers.append(router_out)
        router_out.wait_for(lambda line: line.startswith("hil router: listening on " + endpoint), 10.0)

        session = zenoh.open(client_config(endpoint))
        token_a = session.liveliness().declare_token("hil/rigA/alive")
        token_b = session.liveliness().declare_token("hil/rigB/alive")
        common = ["--connect", endpoint, "--mode", "client", "--json", "--duration", "5"]
        everything = spawn("hil.telemetry.monitor", *common)
        only_a = spawn("hil.telemetry.monitor", *common, "rigA")
        procs += [everything, only_a]
        out_all, out_a = Lines(everything), Lines(only_a)
        readers += [out_all, out_a]

        def is_(kind: str, rig: str) -> Callable[[str], bool]:
            return lambda line: json.loads(line)["kind"] == kind and json.loads(line)["rig"] == rig

        for out in (out_all, out_a):
            out.wait_for(is_("alive", "rigA"), 10.0)
        out_all.wait_for(is_("alive", "rigB"), 10.0)

        tick = 0

        def publish() -> None:
            # Puts until the monitor shows them: its subscriptions may still be on their way to the router.
            nonlocal tick
            tick += 1
            session.put(
                "hil/rigA/telemetry", telemetry(tick, tick * 0.005), encoding=zenoh.Encoding.APPLICATION_JSON
            )
            session.put("hil/rigA/stats", stats(ticks=tick), encoding=zenoh.Encoding.APPLICATION_JSON)
            session.put("hil/rigA/event", b'{"t": 0.0, "kind": "mode", "detail": {"to": "active"}}')
            session.put("hil/rigB/telemetry", telemetry(tick, tick * 0.005, mode="inactive"))

        for out in (out_all, out_a):
            line = out.wait_for(is_("telemetry", "rigA"), 10.0, publish)
            record = json.loads(line)
            assert record["key"] == "hil/rigA/telemetry"
            assert record["payload"]["mode"] == "active"
            assert record["payload"]["ball_position_m"] == 0.1 and record["payload"]["beam_angle_rad"] is None
            out.wait_for(is_("stats", "rigA"), 10.0, publish)
            out.wait_for(is_("event", "rigA"), 10.0, publish)
        out_all.wait_for(is_("telemetry", "rigB"), 10.0, publish)

        token_a.undeclare()
        for out in (out_all, out_a):
            out.wait_for(is_("gone", "rigA"), 10.0)
        token_b.undeclare()
        out_all.wait_for(is_("gone", "rigB"), 10.0)

        for proc, out in ((everything, out_all), (only_a, out_a)):
            assert proc.wait(timeout=10) == 0
            while not out.eof:
                out.poll(1.0)
        assert all(json.loads(line)["rig"] == "rigA" for line in out_a.lines)
        kinds = [json.loads(line)["kind"] for line in out_all.lines]
        assert kinds.index("alive") < kinds.index("telemetry") < kinds.index("gone")

        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=10) == 0
    finally:
        if session is not None:
            session.close()
        for reader in readers:
            reader.close()
        for proc in procs:
            stop(proc)
