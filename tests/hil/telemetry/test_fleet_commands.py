"""``hil fleet`` against real daemons: three gripper rigs (each its own process, real time) behind one
``hil router`` on loopback, and two rigs side by side on their default ports.

The fleet finds every rig by liveliness, lists them, e-stops and clears them all (each rig's own
status says so), turns learning off and on, is refused by every rig under a wrong token, names a
rig that hangs (SIGSTOP: no answer) and one that is gone (SIGKILL: not alive). Two daemons on their
default ports serve distinct HTTP ports and Zenoh endpoints, and their /metrics differ by the rig
label; a taken default port is one line. Bounded waits on output and answers, never fixed sleeps.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import Output, free_port, stop

from hil.config import load_config, ports

ROOT = Path(__file__).resolve().parents[3]
HIL = [sys.executable, "-m", "hil.cli"]
RIGS = ("fleet-x", "fleet-y", "fleet-z")
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def gripper_config(tmp: Path, rig_id: str, extra: str = "") -> Path:
    text = (ROOT / "deploy" / "gripper-sim.toml").read_text()
    text = text.replace('id = "gripper-sim"', f'id = "{rig_id}"')
    text = re.sub(r'^directory = ".*"$', f'directory = "{tmp / "ckpt" / rig_id}"', text, flags=re.M)
    path = tmp / f"{rig_id}.toml"
    path.write_text(text + extra)
    return path


def write_token(path: Path, token: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return path


def start_daemon(cfg: Path, *args: str) -> tuple[subprocess.Popen[bytes], Output]:
    proc = subprocess.Popen(
        [*HIL, "run", str(cfg), "--fresh", "--quiet", "--duration", "120", *args],
        cwd=cfg.parent,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    return proc, Output(proc.stderr)


def fleet(*args: str, timeout_s: float = 60.0) -> tuple[int, dict[str, Any], str]:
    """``hil fleet ... --json``: (exit code, the JSON document, stderr)."""
    proc = subprocess.run(
        [*HIL, "fleet", *args, "--json"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout_s
    )
    doc = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return proc.returncode, doc, proc.stderr


def by_rig(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {r["rig"]: r for r in doc.get("rigs", [])}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A router on a free loopback port and three gripper daemons connected to it as clients."""
    tmp = tmp_path_factory.mktemp("fleet")
    port = free_port()
    router = subprocess.Popen(
        [*HIL, "router", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert "listening" in Output(router.stdout).wait_for("listening", 30.0)
    tokens = tmp / "tokens"
    tokens.mkdir()
    rigs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for i, rig in enumerate(RIGS):
            token = write_token(tokens / f"{rig}.token", f"Fleet-Token-{i}-{'x7Qz' * 8}")
            cfg = gripper_config(
                tmp,
                rig,
                f'\n[telemetry]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                f'token_file = "{tokens}/{{rig_id}}.token"\n',
            )
            rigs[rig], _ = start_daemon(cfg, "--no-api")
            assert token.exists()
        endpoint = f"tcp/127.0.0.1:{port}"
        deadline = time.monotonic() + 40.0
        while True:  # bounded: until the router holds all three liveliness tokens
            code, doc, _ = fleet("status", "--connect", endpoint, "--timeout", "2")
            if code == 0 and set(by_rig(doc)) == set(RIGS):
                break
            assert time.monotonic() < deadline, f"the rigs did not come up: {doc}"
            assert all(p.poll() is None for p in rigs.values()), "a daemon exited"
        yield {"endpoint": endpoint, "tokens": tokens, "rigs": rigs, "tmp": tmp}
    finally:
        for proc in rigs.values():
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)  # a rig the test stopped
            stop(proc)
        stop(router)


def test_status_estop_clear_learning_across_the_fleet(site: dict[str, Any]) -> None:
    ep, tokens = site["endpoint"], str(site["tokens"])
    code, doc, err = fleet("status", "--connect", ep)
    assert code == 0, err
    rows = by_rig(doc)
    assert set(rows) == set(RIGS)
    for row in rows.values():
        assert (row["state"], row["kind"], row["learning"]) == ("ok", "gripper", True), row
        assert row["mode"] in ("active", "inactive") and row["tick"] > 0 and row["uptime_s"] > 0, row

    code, doc, err = fleet("estop", "--connect", ep, "--token-dir", tokens)
    assert code == 0, err
    for rig, row in by_rig(doc).items():
        assert row["state"] == "ok" and row["command"] == "estop", row
        # The tick it took effect on, against the tick the daemon had reached as the query came.
        assert 1 <= row["tick"] - row["received_tick"] <= 10, (rig, row)
    code, doc, err = fleet("status", "--connect", ep)
    assert code == 0 and {r["mode"] for r in doc["rigs"]} == {"estop"}, doc

    code, doc, err = fleet("learning", "--off", "--connect", ep, "--token-dir", tokens, "--rigs", "fleet-*")
    assert code == 0 and {r["learning"] for r in doc["rigs"]} == {False}, (doc, err)
    code, doc, _ = fleet("status", "--connect", ep, "--rigs", "fleet-x,fleet-y")
    assert set(by_rig(doc)) == {"fleet-x", "fleet-y"} and {r["learning"] for r in doc["rigs"]} == {False}
    assert fleet("learning", "--on", "--connect", ep, "--token-dir", tokens)[0] == 0

    code, doc, err = fleet("clear", "--connect", ep, "--token-dir", tokens)
    assert code == 0, err
    code, doc, _ = fleet("status", "--connect", ep)
    assert {r["mode"] for r in doc["rigs"]} <= {"active", "inactive"}, doc
    assert {r["learning"] for r in doc["rigs"]} == {True}, doc


def test_a_wrong_token_is_refused_by_every_rig(site: dict[str, Any]) -> None:
    wrong = "Wrong-Token-" + "k3Pw" * 8
    path = write_token(site["tmp"] / "wrong.token", wrong)
    code, doc, err = fleet("estop", "--connect", site["endpoint"], "--token-file", str(path))
    assert code == 1
    rows = by_rig(doc)
    assert set(rows) == set(RIGS)
    for row in rows.values():
        assert row["state"] == "refused" and "bad signature" in row["reason"], row
    assert all(rig in err for rig in RIGS), err
    assert wrong not in err and wrong not in json.dumps(doc)  # never a token on the screen
    code, doc, _ = fleet("status", "--connect", site["endpoint"])
    assert "estop" not in {r["mode"] for r in doc["rigs"]}, doc  # nothing was applied


def test_a_hung_rig_and_a_killed_rig_are_named(site: dict[str, Any]) -> None:
    ep, tokens = site["endpoint"], str(site["tokens"])
    hung = site["rigs"]["fleet-z"]
    os.kill(hung.pid, signal.SIGSTOP)  # alive to the router (its lease), but answers nothing
    try:
        code, doc, err = fleet("learning", "--on", "--connect", ep, "--token-dir", tokens, "--timeout", "2")
    finally:
        hung.kill()  # SIGKILL: gone without a goodbye
    assert code == 1
    rows = by_rig(doc)
    assert rows["fleet-z"]["state"] == "no answer" and "fleet-z" in err, (rows, err)
    assert rows["fleet-x"]["state"] == rows["fleet-y"]["state"] == "ok", rows
    hung.wait(timeout=10)
    deadline = time.monotonic() + 20.0
    while True:  # bounded: until the router has dropped the killed rig's session and token
        code, doc, err = fleet("status", "--connect", ep, "--timeout", "2")
        if set(by_rig(doc)) == {"fleet-x", "fleet-y"}:
            break
        assert time.monotonic() < deadline, doc
    every = ",".join(RIGS)  # named: a rig that is gone is missed, not silently left out
    code, doc, err = fleet("learning", "--on", "--connect", ep, "--token-dir", tokens, "--rigs", every)
    assert code == 1 and by_rig(doc)["fleet-z"]["state"] == "not alive", doc
    assert "not alive: fleet-z" in err, err


def test_two_daemons_on_default_ports_do_not_clash(tmp_path: Path) -> None:
    """No [api] port, no [telemetry] listen: each rig its own HTTP port and Zenoh endpoint from its id;
    both serve, their /metrics differ by the rig label, and fleet status reaches both peers."""
    ids = ("side-by-side-a", "side-by-side-b")
    configs = [gripper_config(tmp_path, rig) for rig in ids]
    loaded = [load_config(c) for c in configs]
    assert len({ports.api_port(c) for c in loaded}) == 2
    assert len({ports.zenoh_listen(c) for c in loaded}) == 2
    procs = [start_daemon(c) for c in configs]
    try:
        urls = []
        for (_, out), config in zip(procs, loaded, strict=True):
            line = out.wait_for("dashboard and API on", 40.0)
            assert line, out.text
            urls.append(line.split(" on ", 1)[1].strip().rstrip("/"))
            assert urls[-1] == f"http://127.0.0.1:{ports.api_port(config)}", line
        labels = []
        for url in urls:
            with urllib.request.urlopen(f"{url}/metrics", timeout=10) as r:
                text = r.read().decode()
            labels.append(set(re.findall(r'\brig="([^"]+)"', text)))
        assert labels == [{ids[0]}, {ids[1]}], labels
        connect = [a for c in loaded for e in ports.zenoh_listen(c) for a in ("--connect", e)]
        deadline = time.monotonic() + 30.0
        while True:
            code, doc, err = fleet("status", *connect, "--mode", "peer", "--timeout", "2")
            if code == 0 and set(by_rig(doc)) == set(ids):
                break
            assert time.monotonic() < deadline, (doc, err)
    finally:
        for proc, _ in procs:
            stop(proc)
    for proc, _ in procs:
        assert proc.returncode == 0


def test_a_taken_default_port_is_one_line_naming_it_and_what_to_set(tmp_path: Path) -> None:
    import socket

    with socket.socket() as squatter:
        squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        for n in range(50):  # a rig id whose derived port this shared machine leaves free, to squat on
            rig = f"squatted-rig-{n}"
            cfg = gripper_config(tmp_path, rig, "\n[telemetry]\nenabled = false\n")
            port = ports.api_port(load_config(cfg))
            try:
                squatter.bind(("127.0.0.1", port))
                break
            except OSError:
                continue
        squatter.listen()
        proc = subprocess.run(
            [*HIL, "run", str(cfg), "--quiet", "--duration", "5"],
            cwd=tmp_path,
            env=ENV,
            capture_output=True,
            text=True,
            timeout=60,
        )
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"127.0.0.1:{port} (derived from rig id {rig!r}" in lines[0], lines[0]
    assert "[rig] port_slot = N" in lines[0] and "[api] port = N" in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    assert not list((tmp_path / "ckpt").glob("**/*.ckpt"))  # the loop never ran
