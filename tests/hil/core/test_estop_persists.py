"""An operator's e-stop survives a restart: the next process starts e-stopped until a clear."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.rig import build_rig
from hil.core.session import ESTOP_MARKER, RunOptions, Session

ROOT = Path(__file__).resolve().parents[3]


def wait_until(predicate: object, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def run_in_thread(tmp: Path, duration_s: float) -> tuple[Session, threading.Thread]:
    clock = MonotonicClock()
    rig = build_rig(load_config(ROOT / "deploy" / "beam-sim.toml"), clock=clock, seed=0)
    options = RunOptions(seed=0, duration_s=duration_s, resume=True, record_trace=True)
    session = Session(rig, clock, options, checkpoint_dir=tmp)
    thread = threading.Thread(target=session.run)
    thread.start()
    return session, thread


def test_estop_survives_a_restart_until_cleared(tmp_path: Path) -> None:
    first, thread = run_in_thread(tmp_path, 30.0)
    try:
        wait_until(lambda: first.mode == "active")
        assert first.inbox.submit("estop", source="test").wait(5.0)["ok"] is True
        # Applied at the start of a tick; the mode follows in the same tick's lifecycle step.
        wait_until(lambda: first.mode == "estop")
    finally:
        first.stop()
        thread.join(timeout=10)
    marker = tmp_path / ESTOP_MARKER
    assert marker.exists() and "remote e-stop (test)" in marker.read_text()

    second, thread = run_in_thread(tmp_path, 30.0)
    try:
        wait_until(lambda: second.session_ticks >= 5)
        assert second.mode == "estop"
        assert second.mode_changes[0]["mode"] == "estop" and second.mode_changes[0]["tick"] == 0
        assert all(c == 0.0 for c in second.trace_column("command_V")[:5])
        assert any(e[1] == "estop_restored" for e in second.events)
        assert second.inbox.submit("clear", source="test").wait(5.0)["ok"] is True
        wait_until(lambda: second.mode == "active")
        assert not marker.exists()
    finally:
        second.stop()
        thread.join(timeout=10)
