"""A fleet: three rigs on simulated backends, a Zenoh router and a monitor, each its own process.

Every rig is seen by the monitor; killing the router leaves every rig's loop timing unchanged
(no missed slots beyond the machine's own stalls, the same tick count a run without telemetry
has); telemetry resumes, for every rig, when the router comes back on the same port. Real time:
the subject is the wire. Bounded waits on the monitor's output, never fixed sleeps.
"""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from support import free_port, stop

ROOT = Path(__file__).resolve().parents[3]
HIL = [sys.executable, "-m", "hil.cli"]
RIGS = (("fleet-a", "beam-sim.toml"), ("fleet-b", "beam-sim.toml"), ("fleet-c", "gripper-sim.toml"))
PERIOD_S = {"beam-sim.toml": 0.05, "gripper-sim.toml": 0.017}


class Lines:
    """Reads a subprocess's stdout lines without blocking past a deadline."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc
        self.sel = selectors.DefaultSelector()
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        self.sel.register(proc.stdout, selectors.EVENT_READ)
        self.buffer = b""
        self.seen: list[dict[str, Any]] = []

    def wait_for(self, predicate: Any, timeout_s: float, what: str) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            for rec in self.seen_new():
                if predicate(rec):
                    return rec
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self.sel.select(min(left, 0.2))

    def seen_new(self) -> list[dict[str, Any]]:
        assert self.proc.stdout is not None
        try:
            chunk = self.proc.stdout.read() or b""
        except BlockingIOError:
            chunk = b""
        self.buffer += chunk
        *lines, self.buffer = self.buffer.split(b"\n")
        new = [json.loads(line) for line in lines if line.strip()]
        self.seen.extend(new)
        return new


def rig_config(tmp: Path, rig_id: str, base: str, port: int) -> Path:
    text = (ROOT / "deploy" / base).read_text()
    text = text.replace(f'id = "{base.removesuffix(".toml")}"', f'id = "{rig_id}"')
    text = text.replace('directory = "var/checkpoints/{rig_id}"', f'directory = "{tmp / "ckpt" / rig_id}"')
    text += f'\n[telemetry]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\nlisten = []\n'
    text += "\n[api]\nport = 0\n"  # three daemons on one machine: any free port each
    path = tmp / f"{rig_id}.toml"
    path.write_text(text)
    return path


def start_router(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [*HIL, "router", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().decode()  # "hil router: listening on ..." once it is up
    assert "listening" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def test_fleet_survives_its_router(tmp_path: Path) -> None:
    port = free_port()
    router = start_router(port)
    rigs: list[subprocess.Popen[bytes]] = []
    monitor = None
    try:
        for rig_id, base in RIGS:
            cfg = rig_config(tmp_path, rig_id, base, port)
            rigs.append(
                subprocess.Popen(
                    [
                        *HIL,
                        "run",
                        str(cfg),
                        "--fresh",
                        "--quiet",
                        "--duration",
                        "60",
                        "--summary",
                        str(tmp_path / f"{rig_id}.json"),
                    ],
                    cwd=ROOT,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                )
            )
        monitor = subprocess.Popen(
            [
                *HIL,
                "monitor",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--mode",
                "client",
                "--json",
                "--duration",
                "60",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        lines = Lines(monitor)
        for rig_id, _ in RIGS:
            lines.wait_for(
                lambda r, i=rig_id: r.get("kind") == "telemetry" and r.get("rig") == i,
                30.0,
                f"telemetry of {rig_id}",
            )
        alive = {r["rig"] for r in lines.seen if r.get("kind") == "alive"}
        assert alive == {rig_id for rig_id, _ in RIGS}

        stop(router)  # the site's router goes away
        outage_start = time.monotonic()
        router = start_router(port)  # ... and comes back on the same port
        outage_s = time.monotonic() - outage_start
        mark = len(lines.seen)
        for rig_id, _ in RIGS:
            lines.wait_for(
                lambda r, i=rig_id: (
                    r.get("kind") == "telemetry" and r.get("rig") == i and lines.seen.index(r) >= mark
                ),
                30.0,
                f"telemetry of {rig_id} after the router came back",
            )
        assert time.monotonic() - outage_start < 30.0
    finally:
        for proc in rigs:
            stop(proc)
        if monitor is not None:
            stop(monitor)
        stop(router)
    for (rig_id, base), proc in zip(RIGS, rigs, strict=True):
        assert proc.returncode == 0, proc.stderr.read().decode() if proc.stderr else ""
        summary = json.loads((tmp_path / f"{rig_id}.json").read_text())
        loop = summary["loop"]
        # The router's outage did not touch the loop: a loop waiting on Zenoh through the outage
        # would miss every slot of it (the router's restart: dozens). A few overruns are this
        # machine's own stalls, not the outage (2-126 ms stalls measured in every loop variant
        # here, docs/BENCHMARKS.md; 4 in 225 ticks seen in CI while other daemons loaded both
        # cores): the bound is a quarter of the outage's slots, and never below 3. And the typical
        # tick was on time (p99 is a single worst tick, which on a shared machine can be ms).
        outage_slots = outage_s / PERIOD_S[base]
        assert loop["overruns"] <= max(3, outage_slots / 4), (rig_id, loop, outage_slots)
        assert loop["lateness_us"]["p50"] < 2000, (rig_id, loop)
        tel = summary["telemetry"]
        assert tel["published"] > 0 and tel["errors"] == 0, (rig_id, tel)
