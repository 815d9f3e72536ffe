"""Telemetry and remote commands over real Zenoh sessions on loopback (a port picked per test).

The daemon side is a real-time Session on the simulated beam in a thread with its Telemetry; the
other side is a separate Zenoh session (a peer connected to the daemon's listen endpoint), as
``hil monitor`` or an operator's script would be.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port, wait_for

from hil.common.errors import ConfigError
from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.filters import STATE_NAMES
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session
from hil.telemetry.command_auth import sign_command, verify_reply
from hil.telemetry.publisher import Telemetry, read_token

ROOT = Path(__file__).resolve().parents[3]
TOKEN = "s3cret-token-for-tests"


def client_session(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Daemon:
    """A real-time beam session with telemetry, run in a thread."""

    def __init__(
        self, tmp: Path, port: int, duration_s: float, token: str | None, config_name: str = "beam-sim.toml"
    ) -> None:
        config = load_config(ROOT / "deploy" / config_name)
        tel_cfg = replace(config.telemetry, listen=(f"tcp/127.0.0.1:{port}",))
        config = replace(config, telemetry=tel_cfg, rig=replace(config.rig, id="rigT"))
        clock = MonotonicClock()
        rig = build_rig(config, clock=clock, seed=0)
        self.telemetry = Telemetry(tel_cfg, "rigT", token=token)
        options = RunOptions(
            seed=0, duration_s=duration_s, checkpoints=False, resume=False, record_trace=True
        )
        self.session = Session(rig, clock, options, telemetry=self.telemetry)
        self.telemetry.stats_provider = self.session.telemetry_stats
        self.telemetry.status_provider = self.session.telemetry_status
        self.summary: dict[str, Any] = {}
        self.thread = threading.Thread(target=self._run, name="daemon")

    def _run(self) -> None:
        self.summary = self.session.run()

    def __enter__(self) -> Daemon:
        self.telemetry.start()
        self.thread.start()
        wait_for(lambda: self.telemetry.session is not None, 10.0, "the daemon's Zenoh session")
        return self

    def __exit__(self, *exc: object) -> None:
        self.session.stop()
        self.thread.join(timeout=10.0)
        self.telemetry.close()


@pytest.fixture
def port() -> Iterator[int]:
    yield free_port()


def query(session: zenoh.Session, key: str, body: dict[str, Any] | None) -> dict[str, Any]:
    payload = None if body is None else json.dumps(body)
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    assert replies[0].ok is not None, replies[0].err
    return json.loads(replies[0].ok.payload.to_bytes())


def signed(cmd: str, on: bool | None = None, key: str = TOKEN, rig: str = "rigT") -> dict[str, Any]:
    return sign_command(key, rig, cmd, on)


def test_every_tick_and_the_keys_arrive(tmp_path: Path, port: int) -> None:
    got: dict[str, list[dict[str, Any]]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.setdefault(str(sample.key_expr), []).append(json.loads(sample.payload.to_bytes()))

    with Daemon(tmp_path, port, 4.0, TOKEN) as daemon:
        sub_session = client_session(port)
        try:
            alive = []
            token_sub = sub_session.liveliness().declare_subscriber("hil/*/alive", alive.append, history=True)
            sub = sub_session.declare_subscriber("hil/rigT/**", on_sample)
            wait_for(lambda: len(alive) > 0, 5.0, "the liveliness token")
            status = query(sub_session, "hil/rigT/status", None)
            assert status["rig"] == "rigT" and status["mode"] in ("active", "inactive")
            assert len(status["config_digest"]) == 16
            assert status["sensors"] == [
                {"name": "ball_position_m", "unit": "m"},
                {"name": "beam_angle_rad", "unit": "rad"},
                {"name": "left_contact", "unit": "1"},
                {"name": "right_contact", "unit": "1"},
            ]
            assert [(c["name"], c["unit"]) for c in status["state"]] == [
                ("ball_position_m", "m"),
                ("ball_velocity_m_s", "m/s"),
                ("beam_angle_rad", "rad"),
                ("beam_rate_rad_s", "rad/s"),
            ]
            wait_for(lambda: "hil/rigT/stats" in got, 5.0, "a stats message")
            daemon.thread.join(timeout=10.0)
            wait_for(
                lambda: daemon.telemetry.counters["queued"] == daemon.summary.get("ticks"), 5.0, "all ticks"
            )
            daemon.telemetry.close()  # drains the queue
            # The last puts may still be on their way to the subscriber's session (seen once in a
            # full run on 2 busy cores: 78 of 79): wait for the run's last tick, boundedly.
            last = daemon.summary["ticks"] - 1

            def arrived() -> bool:
                with lock:
                    return any(m["tick"] == last for m in got.get("hil/rigT/telemetry", []))

            wait_for(arrived, 5.0, f"tick {last}'s telemetry")
            first = got["hil/rigT/telemetry"][0]["tick"]
            ticks = [m["tick"] for m in got["hil/rigT/telemetry"]]
            sub.undeclare()
            token_sub.undeclare()
        finally:
            sub_session.close()
    # Every tick from the first one the subscriber saw, none missing, none twice, in order.
    assert ticks == list(range(first, first + len(ticks)))
    assert ticks[-1] == daemon.summary["ticks"] - 1
    sample = got["hil/rigT/telemetry"][-1]
    # Each reading is a field named by its sensor (Foxglove's /hil/rigT/telemetry.ball_position_m),
    # the estimate an object keyed by the state's names.
    assert list(sample) == ["t", "tick", "ball_position_m", "beam_angle_rad", "left_contact", "right_contact",
                            "filtered", "action", "command", "reward", "failure", "safety", "lateness_us",
                            "mode"]  # fmt: skip
    assert tuple(sample["filtered"]) == STATE_NAMES
    assert abs(sample["ball_position_m"]) < 0.25 and sample["left_contact"] in (0.0, 1.0)
    row = daemon.session.trace[sample["tick"] - daemon.summary["ticks"]]  # the trace of the same tick
    columns = daemon.session.trace_columns
    assert sample["t"] == row[columns.index("t")]
    assert sample["ball_position_m"] == row[columns.index("raw.ball_position_m")]
    assert sample["filtered"]["beam_rate_rad_s"] == row[columns.index("est.3")]
    stats = got["hil/rigT/stats"][-1]
    assert stats["loop"]["lateness_us"]["p99"] is not None and stats["telemetry"]["dropped"] == 0
    assert 15 < stats["tick_rate_hz"] < 25 or stats["tick_rate_hz"] == 0.0
    assert set(stats["model"]["channels"]) == {"ball_position_m", "beam_angle_rad"}  # the drift watch
    assert stats["model"]["drift"] is False


def test_a_gripper_tick_names_its_sensors_and_its_estimate(tmp_path: Path, port: int) -> None:
    got: list[dict[str, Any]] = []
    with Daemon(tmp_path, port, 30.0, None, config_name="gripper-sim.toml"):
        sub_session = client_session(port)
        try:
            sub = sub_session.declare_subscriber(
                "hil/rigT/telemetry", lambda sample: got.append(json.loads(sample.payload.to_bytes()))
            )
            wait_for(lambda: len(got) >= 3, 10.0, "three gripper ticks")
            status = query(sub_session, "hil/rigT/status", None)
            sub.undeclare()
        finally:
            sub_session.close()
    tick = got[-1]
    sensors = [c["name"] for c in status["sensors"]]
    assert sensors == ["slip_mm_s", "force_mN", "finger_gap_mm", "contact", "crush_button", "dropped"]
    assert [c["unit"] for c in status["sensors"]] == ["mm/s", "mN", "mm", "1", "1", "1"]
    assert status["state"] == [{"name": "slip_mm_s", "unit": "mm/s"}, {"name": "force_mN", "unit": "mN"}]
    assert [k for k in tick if k in sensors] == sensors and "obs" not in tick
    assert list(tick["filtered"]) == ["slip_mm_s", "force_mN"]


def test_describe_refuses_names_a_tick_cannot_carry() -> None:
    telemetry = Telemetry(load_config(ROOT / "deploy" / "beam-sim.toml").telemetry, "rigD")  # never started
    with pytest.raises(ValueError, match="'mode' is a field of the telemetry tick"):
        telemetry.describe([("mode", "1")], [])
    with pytest.raises(ValueError, match=r"estimate name 'ball\.x' is not a plain identifier"):
        telemetry.describe([], [("ball.x", "m")])
    with pytest.raises(ValueError, match="duplicate sensor names"):
        telemetry.describe([("force_mN", "mN"), ("force_mN", "mN")], [])
    telemetry.describe([("force_mN", "mN")], [("force_mN", "mN")])  # a sensor and its estimate: fine


def test_commands_need_the_token_and_estop_makes_the_next_command_safe(tmp_path: Path, port: int) -> None:
    with Daemon(tmp_path, port, 30.0, TOKEN) as daemon:
        s = client_session(port)
        try:
            wait_for(lambda: daemon.session.session_ticks > 5, 5.0, "the loop")
            for body, reason in (
                (None, "no payload"),
                ({"token": TOKEN}, "a bare token is refused"),
                ({"on": True}, 'needs "nonce" and "mac"'),
                (signed("estop", key="another-token-of-enough-length-1234"), "bad signature"),
                ({**signed("estop"), "on": "yes"}, '"on" must be true or false'),
                (signed("clear"), "signed for another rig or command"),
                (signed("estop", rig="rigX"), "signed for another rig or command"),
            ):
                reply = query(s, "hil/rigT/cmd/estop", body)
                assert reply["ok"] is False and reason in reply["reason"], reply
            assert not daemon.session.rig.safety.estopped
            body = signed("estop")
            reply = query(s, "hil/rigT/cmd/estop", body)
            assert reply["ok"] is True and verify_reply(TOKEN, body["nonce"], reply)
            assert not verify_reply("another-token-of-enough-length-1234", body["nonce"], reply)
            k = reply["tick"]
            assert daemon.session.rig.safety.estopped
            wait_for(lambda: daemon.session.session_ticks > k + 3, 5.0, "three more ticks")
            commands = daemon.session.trace_column("command_V")
            assert all(c == 0.0 for c in commands[k : k + 3])
            refused = [e for e in daemon.session.events if e[1] == "command_refused"]
            assert refused == []  # refusals are telemetry events, not loop events
            off = query(s, "hil/rigT/cmd/learning", signed("learning", False))
            assert off["ok"] is True and daemon.session.learning is False
            crush = query(s, "hil/rigT/cmd/crush", signed("crush", True))
            assert crush["ok"] is False and "no operator button" in crush["reason"]
            clear = query(s, "hil/rigT/cmd/clear", signed("clear"))
            assert clear["ok"] is True and clear["was_latched"] is True
            assert not daemon.session.rig.safety.estopped
        finally:
            s.close()
    assert daemon.telemetry.counters["commands_refused"] == 7
    assert daemon.telemetry.counters["commands_accepted"] == 4


def test_without_a_token_file_commands_are_refused(tmp_path: Path, port: int) -> None:
    with Daemon(tmp_path, port, 30.0, None) as daemon:
        s = client_session(port)
        try:
            reply = query(s, "hil/rigT/cmd/estop", signed("estop"))
        finally:
            s.close()
        assert reply["ok"] is False and "no telemetry.token_file" in reply["reason"]
        assert not daemon.session.rig.safety.estopped


def test_token_file_must_be_private(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError, match="make it 0600"):
        read_token(path)
    os.chmod(path, 0o600)
    assert read_token(path) == TOKEN
    path.write_text("")
    with pytest.raises(ConfigError, match="is empty"):
        read_token(path)
    with pytest.raises(ConfigError, match="cannot read"):
        read_token(tmp_path / "missing")


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"\xff\xfe not utf-8 \x80", "is not UTF-8"),
        (b"short", "too weak"),
        (b"aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "too weak"),
        (b"two tokens-on-one-line-aaaaaaaaaaaaaaaa", "whitespace or control"),
        (b"x" * 5000, "one short line"),
    ],
)
def test_a_bad_token_file_is_one_config_error(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "token"
    path.write_bytes(content)
    os.chmod(path, 0o600)
    with pytest.raises(ConfigError, match=problem) as err:
        read_token(path)
    assert "\n" not in str(err.value)
    assert content.decode("latin-1")[:20] not in str(err.value)  # the token is never repeated


def test_a_token_file_owned_by_another_user_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(TOKEN)
    os.chmod(path, 0o600)
    os.chown(path, os.geteuid() + 1, -1) if os.geteuid() == 0 else pytest.skip("needs root to chown")
    with pytest.raises(ConfigError, match="owned by uid"):
        read_token(path)


def test_generated_tokens_are_strong_and_weak_ones_are_not() -> None:
    import secrets

    from hil.telemetry.publisher import MIN_TOKEN_BITS, token_bits

    assert token_bits(secrets.token_urlsafe(32)) >= MIN_TOKEN_BITS
    assert token_bits(secrets.token_hex(16)) >= MIN_TOKEN_BITS
    assert token_bits("password123") < MIN_TOKEN_BITS


def test_no_router_never_blocks_the_loop(tmp_path: Path) -> None:
    """Client mode with nobody to connect to: the loop runs on, telemetry counts what it dropped."""
    config = load_config(ROOT / "deploy" / "beam-sim.toml")
    tel_cfg = replace(config.telemetry, mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",), listen=())
    clock = MonotonicClock()
    rig = build_rig(config, clock=clock, seed=0)
    telemetry = Telemetry(tel_cfg, "rigN")
    session = Session(rig, clock, RunOptions(seed=0, duration_s=1.0, checkpoints=False, resume=False),
                      telemetry=telemetry)  # fmt: skip
    telemetry.stats_provider = session.telemetry_stats
    telemetry.start()
    try:
        summary = session.run()
    finally:
        telemetry.close()
    # Nothing to connect to never holds the loop up (a blocked loop would miss most of the 20 slots);
    # one missed slot is at most the VM's own stall.
    assert summary["ticks"] >= 19 and summary["loop"]["overruns"] <= 1
    stats = telemetry.stats()
    assert stats["connected"] is False and stats["open_attempts"] >= 1 and stats["published"] == 0
    assert stats["dropped"] >= 20 and stats["last_error"].startswith("open")


def test_a_lost_subscriber_side_shows_as_unreached_seconds(tmp_path: Path, port: int) -> None:
    """A put to nobody neither raises nor drops: the 1 Hz stats count the peers reached instead."""
    with Daemon(tmp_path, port, duration_s=30.0, token=None) as d:
        other = client_session(port)
        try:
            wait_for(lambda: d.telemetry.remote_nodes == 1, 10.0, "the daemon to see the other peer")
            assert d.telemetry.counters["seconds_unreached"] == 0
        finally:
            other.close()
        wait_for(lambda: d.telemetry.counters["seconds_unreached"] >= 1, 10.0, "an unreached second")
        stats = d.telemetry.stats()
        assert stats["remote_nodes"] == 0 and stats["errors"] == 0
        assert d.telemetry.last_stats["telemetry"]["remote_nodes"] == 0


def query_raw(session: zenoh.Session, key: str, payload: str) -> dict[str, Any]:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    assert replies[0].ok is not None, replies[0].err
    return json.loads(replies[0].ok.payload.to_bytes())


def test_a_lone_surrogate_token_is_refused_and_commands_keep_working(tmp_path: Path, port: int) -> None:
    # '{"token": "\\ud800"}' is valid JSON whose string does not encode to UTF-8: it once raised in
    # the token check, the query went unanswered and the command thread ended.
    with Daemon(tmp_path, port, 30.0, TOKEN) as daemon:
        s = client_session(port)
        try:
            wait_for(lambda: daemon.session.session_ticks > 5, 5.0, "the loop")
            for _ in range(3):
                for raw in ('{"token": "\\ud800"}', '{"nonce": "\\ud800", "mac": "\\ud800", "t": 1}'):
                    reply = query_raw(s, "hil/rigT/cmd/estop", raw)
                    assert (reply["ok"] is False and "token" in reply["reason"]) or "nonce" in reply["reason"]
            assert daemon.telemetry.commands_alive()
            assert query(s, "hil/rigT/cmd/estop", signed("estop"))["ok"] is True
        finally:
            s.close()


class _ThreadKiller(BaseException):
    """Not an Exception: what would end the command thread if anything let it through."""


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_an_error_answering_is_replied_and_a_dead_command_thread_is_restarted(
    tmp_path: Path, port: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    with Daemon(tmp_path, port, 30.0, TOKEN) as daemon:
        s = client_session(port)
        tel = daemon.telemetry
        try:
            wait_for(lambda: daemon.session.session_ticks > 5, 5.0, "the loop")
            real_submit = tel.inbox.submit

            def broken(*a: Any, **k: Any) -> Any:
                raise RuntimeError("boom")

            monkeypatch.setattr(tel.inbox, "submit", broken)
            reply = query(s, "hil/rigT/cmd/estop", signed("estop"))
            assert reply["ok"] is False and "internal error" in reply["reason"]
            assert tel.commands_alive()

            def kill(*a: Any, **k: Any) -> Any:
                raise _ThreadKiller

            monkeypatch.setattr(tel.inbox, "submit", kill)
            # The thread dies on this one (its query goes unanswered: the client times out).
            list(s.get("hil/rigT/cmd/estop", payload=json.dumps(signed("estop")), timeout=1.0))
            wait_for(lambda: tel.counters["command_thread_restarts"] == 1, 5.0, "the restart")
            monkeypatch.setattr(tel.inbox, "submit", real_submit)
            assert query(s, "hil/rigT/cmd/estop", signed("estop"))["ok"] is True
        finally:
            s.close()


def test_refused_command_events_are_rate_limited() -> None:
    config = load_config(ROOT / "deploy" / "beam-sim.toml")
    tel = Telemetry(config.telemetry, "rigR", token=TOKEN)
    for _ in range(100):
        tel._refused_event("estop", "bad or missing token")
    events = [p for kind, p in tel._other if kind == "event"]
    assert len(events) == 10
    tel._refused_window_s -= 1.0  # the next second
    tel._refused_event("estop", "bad or missing token")
    assert tel._other[-1][1]["detail"]["suppressed"] == 90


def test_a_captured_command_replayed_is_refused_and_an_impostor_reply_is_detected(
    tmp_path: Path, port: int
) -> None:
    """An eavesdropper on the router (here: a queryable an attacker declared) learns a signed
    e-stop; replaying it is refused, and its own answer fails the client's reply check."""
    with Daemon(tmp_path, port, 30.0, TOKEN) as daemon:
        s = client_session(port)
        try:
            wait_for(lambda: daemon.session.session_ticks > 5, 5.0, "the loop")
            body = signed("clear")
            first = query(s, "hil/rigT/cmd/clear", body)
            assert first["ok"] is True and verify_reply(TOKEN, body["nonce"], first)
            again = query(s, "hil/rigT/cmd/clear", body)  # the captured bytes, sent again
            assert again["ok"] is False and "replayed" in again["reason"]
            assert verify_reply(TOKEN, body["nonce"], again)  # the refusal is the daemon's
            stale = sign_command(TOKEN, "rigT", "estop", now=time.time() - 120.0)
            refused = query(s, "hil/rigT/cmd/estop", stale)
            assert refused["ok"] is False and "stale" in refused["reason"]
            assert not daemon.session.rig.safety.estopped
            # An impostor answers with whatever it likes: the MAC gives it away.
            fake = {"ok": True, "command": "estop", "tick": 1, "nonce": body["nonce"], "mac": "0" * 64}
            assert not verify_reply(TOKEN, body["nonce"], fake)
            assert not verify_reply(TOKEN, body["nonce"], {k: v for k, v in first.items() if k != "mac"})
        finally:
            s.close()
    assert daemon.telemetry.counters["commands_accepted"] == 1


def test_command_verifier_window_and_nonces_on_an_injected_clock() -> None:
    from hil.telemetry.command_auth import REPLAY_WINDOW_S, CommandVerifier

    now = [1000.0]
    v = CommandVerifier(TOKEN, "rigT", now=lambda: now[0])
    body = sign_command(TOKEN, "rigT", "estop", now=now[0])
    assert v.check("estop", body) is None
    assert "replayed" in (v.check("estop", body) or "")
    now[0] += REPLAY_WINDOW_S + 1.0
    assert "stale" in (v.check("estop", sign_command(TOKEN, "rigT", "estop", now=1000.0)) or "")
    assert v.check("estop", sign_command(TOKEN, "rigT", "estop", now=now[0])) is None
    tampered = {**sign_command(TOKEN, "rigT", "learning", False, now=now[0]), "on": True}
    assert v.check("learning", tampered) == "bad signature"


def test_hil_command_applies_a_signed_estop_and_detects_an_impostor(
    tmp_path: Path, port: int, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.cli import main

    token_file = tmp_path / "rig.token"
    token_file.write_text(TOKEN + "\n")
    os.chmod(token_file, 0o600)
    connect = ["--connect", f"tcp/127.0.0.1:{port}", "--mode", "peer", "--token-file", str(token_file)]
    with Daemon(tmp_path, port, 30.0, TOKEN) as daemon:
        wait_for(lambda: daemon.session.session_ticks > 5, 5.0, "the loop")
        assert main(["command", "rigT", "estop", *connect]) == 0
        assert json.loads(capsys.readouterr().out)["ok"] is True
        assert daemon.session.rig.safety.estopped
    # An impostor that the operator reaches instead of the rig declares its queryable and answers
    # "ok" (it saw the signed query, but has no token to sign an answer with).
    fake_port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{fake_port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    impostor = zenoh.open(conf)
    try:
        fake = impostor.declare_queryable(
            "hil/rigT/cmd/estop", lambda q: q.reply(q.key_expr, json.dumps({"ok": True, "tick": 1}))
        )
        via_impostor = [
            "--connect",
            f"tcp/127.0.0.1:{fake_port}",
            "--mode",
            "peer",
            "--token-file",
            str(token_file),
        ]
        assert main(["command", "rigT", "estop", *via_impostor, "--timeout", "3"]) == 4
        assert "none signed by the rig's token" in capsys.readouterr().err
        fake.undeclare()
    finally:
        impostor.close()
