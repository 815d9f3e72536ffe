"""schemathesis against the OpenAPI document the daemon serves: every answer is declared.

A real session on the simulated beam ticks in real time in a thread; the daemon's API
(:class:`hil.service.api.ApiServer`, the dashboard included) serves it on 127.0.0.1 and a free
port. schemathesis' CLI, run as a subprocess, loads ``/openapi.json`` from it and sends requests
generated from the document, with the bearer token, to every operation (the document's own route
too): its coverage phase (missing and wrong values, other methods) and its fuzzing phase, with
every check it has. ``schemathesis.toml`` beside this file lists the two intended answers its
defaults would count as failures: ``GET /health``'s declared 503 and ``GET /ws``'s 101.

The read limits are off for this server (as in test_api.py's property test): schemathesis asks
far faster than the 20 reads per second a peer may make, and would spend the run waiting for 429s;
test_api.py checks those 429s against the document.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from support import wait_for

from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.control import LiveFeed
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session
from hil.service.api import ApiServer

pytest.importorskip("schemathesis")

ROOT = Path(__file__).resolve().parents[3]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"
CONFIG = Path(__file__).with_name("schemathesis.toml")
TOKEN = "schemathesis-token-0123456789"
MAX_EXAMPLES = 10
"""Examples per operation in the fuzzing phase (the coverage phase adds its own, a bounded set)."""
SEED = int(os.environ.get("HIL_SCHEMATHESIS_SEED", "1"))
"""Fixed, so that CI sends the same requests each run; set HIL_SCHEMATHESIS_SEED to explore others."""
DEADLINE_S = 50.0
"""The whole schemathesis run (it takes ~15 s on 2 cores); beyond this the test fails."""


@contextmanager
def running_session() -> Iterator[Session]:
    """A session on the simulated beam, ticking in real time in a thread until the block ends."""
    cfg = load_config(BEAM_SIM)
    clock = MonotonicClock()
    rig = build_rig(cfg, clock=clock, seed=0)
    feed = LiveFeed(sensor_names=tuple(c.name for c in rig.backend.spec.sensors))
    options = RunOptions(seed=0, duration_s=2 * DEADLINE_S, checkpoints=False, resume=False)
    session = Session(rig, clock, options, feed=feed)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            session.run()
        except BaseException as exc:  # reported by the test, not lost in the thread
            errors.append(exc)

    thread = threading.Thread(target=run, name="schemathesis-session")
    thread.start()
    try:
        wait_for(lambda: session.mode == "active" or errors, 10.0, "the session's first active tick")
        assert not errors, errors
        yield session
    finally:
        session.stop()
        thread.join(5.0)
    assert not thread.is_alive(), "the session did not stop"
    assert not errors, errors


def test_schemathesis_finds_every_answer_declared(tmp_path: Path) -> None:
    report_dir = tmp_path / "report"
    with running_session() as session, ApiServer(session, TOKEN, "127.0.0.1", 0, limits=False) as server:
        with urllib.request.urlopen(f"{server.url}/openapi.json", timeout=5.0) as reply:
            document = json.loads(reply.read())
        command = [
            sys.executable, "-m", "schemathesis.cli", "--no-color", "--config-file", str(CONFIG),
            "run", f"{server.url}/openapi.json",
            "--include-path-regex", "^/",  # every operation: by default the document's own is left out
            "--checks", "all",
            "--header", f"Authorization: Bearer {TOKEN}",
            "--max-examples", str(MAX_EXAMPLES),
            "--seed", str(SEED),
            "--request-timeout", "5",
            "--report", "json", "--report-dir", str(report_dir),
        ]  # fmt: skip
        try:
            done = subprocess.run(
                command, cwd=tmp_path, capture_output=True, text=True, timeout=DEADLINE_S, check=False
            )
        except subprocess.TimeoutExpired as exc:
            pytest.fail(f"schemathesis did not finish within {DEADLINE_S:g} s:\n{exc.stdout}")
        assert session.session_ticks > 0
    out = done.stdout + done.stderr
    reports = sorted(report_dir.glob("*.json"))
    assert done.returncode == 0 and reports, out
    report = json.loads(reports[-1].read_text())
    operations = sum(len(item) for item in document["paths"].values())
    counts = report["operations"]
    assert (counts["total"], counts["selected"], counts["tested"]) == (operations,) * 3, counts
    assert counts["errored"] == 0 and report["errors"] == [] and report["failures"] == [], out
    assert report["complete"] and report["exit_code"] == 0
    phases = report["phases"]
    assert phases["coverage"]["status"] == phases["fuzzing"]["status"] == "success", phases
    cases = report["test_cases"]
    assert cases["generated"] >= operations * 5 and cases["with_failures"] == 0, cases
    # The numbers the run ended with, for the log of a CI run (pytest -rA shows them).
    print(f"schemathesis: {counts['tested']} operations, {cases['generated']} test cases, "
          f"{report['running_time']:.1f} s")  # fmt: skip
