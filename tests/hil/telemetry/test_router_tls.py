"""The shipped TLS router (deploy/zenoh-router-tls.json5) on loopback, with certificates made by
deploy/make-certs.sh: a rig publishes and answers under its own keys only, an operator reads, and
a client with a CA-signed certificate the access control does not name (or another rig's) can
neither fake the rig's telemetry nor answer its e-stop; a client without a certificate gets nothing.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port, wait_for

from hil.config import load_config
from hil.telemetry import router
from hil.telemetry.publisher import Telemetry

ROOT = Path(__file__).resolve().parents[3]
DEPLOY = ROOT / "deploy"
NAMES = ("rig-beam-can", "rig-gripper-serial", "operator", "spoofer")

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("tls")
    subprocess.run(
        [str(DEPLOY / "make-certs.sh"), str(d), "127.0.0.1", *NAMES], check=True, capture_output=True
    )
    return d


def _tls(conf: zenoh.Config, certs: Path, name: str | None) -> None:
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    if name is not None:
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(certs / f"{name}.pem")))
        conf.insert_json5(
            "transport/link/tls/connect_private_key", json.dumps(str(certs / f"{name}-key.pem"))
        )
        conf.insert_json5("transport/link/tls/enable_mtls", "true")


def router_config(certs: Path, port: int, *, access_control: bool = True) -> zenoh.Config:
    """deploy/zenoh-router-tls.json5 on a loopback port, with the test's certificates."""
    conf = router.build_config(
        listen=[f"tls/127.0.0.1:{port}"], config_file=DEPLOY / "zenoh-router-tls.json5"
    )
    for key, name in (("root_ca_certificate", "ca"), ("listen_certificate", "router")):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / f"{name}.pem")))
    conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(certs / "router-key.pem")))
    if not access_control:
        conf.insert_json5("access_control/enabled", "false")
    return conf


@pytest.fixture
def tls_router(certs: Path) -> Iterator[int]:
    port = free_port()
    session = zenoh.open(router_config(certs, port))
    try:
        yield port
    finally:
        session.close()


def client(port: int, certs: Path, name: str | None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    _tls(conf, certs, name)
    return zenoh.open(conf)


def test_only_the_rig_publishes_and_answers_under_its_keys(tls_router: int, certs: Path) -> None:
    port = tls_router
    base = load_config(DEPLOY / "beam-sim.toml").telemetry
    tls = {
        "root_ca_certificate": str(certs / "ca.pem"),
        "connect_certificate": str(certs / "rig-beam-can.pem"),
        "connect_private_key": str(certs / "rig-beam-can-key.pem"),
        "enable_mtls": "true",
    }
    tel_cfg = replace(base, mode="client", connect=(f"tls/localhost:{port}",), listen=(), tls=tls)
    daemon = Telemetry(tel_cfg, "beam-can", token=None)  # the real rig side: its Zenoh config path
    got: list[tuple[str, Any]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    operator = client(port, certs, "operator")
    spoofer = client(port, certs, "spoofer")
    other_rig = client(port, certs, "rig-gripper-serial")
    daemon.start()
    try:
        wait_for(lambda: daemon.session is not None, 10.0, "the rig's TLS session")
        sub = operator.declare_subscriber("hil/beam-can/event", on_sample)
        fake = spoofer.declare_queryable(
            "hil/beam-can/cmd/estop", lambda q: q.reply(q.key_expr, '{"ok": true}')
        )
        fake2 = other_rig.declare_queryable(
            "hil/beam-can/cmd/estop", lambda q: q.reply(q.key_expr, '{"ok": 1}')
        )

        def published() -> bool:
            daemon.publish("event", {"kind": "real"})
            spoofer.put("hil/beam-can/event", json.dumps({"kind": "spoofed"}))
            other_rig.put("hil/beam-can/event", json.dumps({"kind": "cross-rig"}))
            with lock:
                return any(p.get("kind") == "real" for _, p in got)

        wait_for(published, 10.0, "the rig's own event at the operator")
        answers = [
            json.loads(r.ok.payload.to_bytes())
            for r in operator.get("hil/beam-can/cmd/estop", timeout=2.0)
            if r.ok
        ]
        # One answer, the rig's own (this rig has no token: it refuses); neither impostor's "ok".
        assert len(answers) == 1 and "no telemetry.token_file" in answers[0]["reason"], answers
        with lock:
            kinds = {p.get("kind") for _, p in got}
        # Only the rig's own events arrive: "real", and (racing the snapshot) the command_refused
        # event the rig itself publishes for the unsigned estop above; never the impostors'.
        assert "real" in kinds and kinds <= {"real", "command_refused"}, kinds
        sub.undeclare()
        fake.undeclare()
        fake2.undeclare()
    finally:
        daemon.close()
        for s in (operator, spoofer, other_rig):
            s.close()


def test_a_client_without_a_certificate_gets_nothing(tls_router: int, certs: Path) -> None:
    try:
        anonymous = client(tls_router, certs, None)
    except zenoh.ZError:
        return  # refused at the handshake: nothing to read
    try:
        replies = list(anonymous.get("hil/**", timeout=1.0))
        assert replies == []
    finally:
        anonymous.close()


def test_control_without_the_access_control_the_spoofer_gets_through(certs: Path) -> None:
    """The same router with access_control disabled: the spoofed event does arrive, so it is the
    access control (not TLS) that stops it above."""
    port = free_port()
    session = zenoh.open(router_config(certs, port, access_control=False))
    operator = client(port, certs, "operator")
    spoofer = client(port, certs, "spoofer")
    got: list[bytes] = []
    try:
        sub = operator.declare_subscriber("hil/beam-can/event", lambda s: got.append(s.payload.to_bytes()))

        def arrived() -> bool:
            spoofer.put("hil/beam-can/event", b'{"kind": "spoofed"}')
            return bool(got)

        wait_for(arrived, 10.0, "the spoofed event (no access control)")
        sub.undeclare()
    finally:
        for s in (operator, spoofer, session):
            s.close()
