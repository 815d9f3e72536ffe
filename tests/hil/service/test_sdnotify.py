"""sd_notify against a fake NOTIFY_SOCKET (a real unix datagram socket, path and abstract).

A real-time beam session in a thread: READY=1 after the first good read, WATCHDOG=1 at half of
WATCHDOG_USEC while the loop keeps time, none while it stalls (the backend's read hangs), WATCHDOG
again once it is back, STATUS= lines, and STOPPING=1 at the end.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from hil.config import load_config
from hil.core.clock import MonotonicClock
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session
from hil.service.sdnotify import SystemdNotifier

ROOT = Path(__file__).resolve().parents[3]


class StallingBackend:
    """Delegates to the simulated beam; ``stall.set()`` makes the next read hang until ``resume``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.spec = inner.spec
        self.stall = threading.Event()
        self.resume = threading.Event()
        self.stalled_at: float | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def read(self) -> Any:
        if self.stall.is_set():
            self.stall.clear()
            self.stalled_at = time.monotonic()
            self.resume.wait(5.0)
        return self.inner.read()


def receive(sock: socket.socket, until: Any, timeout_s: float) -> list[tuple[float, str]]:
    got: list[tuple[float, str]] = []
    deadline = time.monotonic() + timeout_s
    sock.settimeout(0.05)
    while time.monotonic() < deadline:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        got.append((time.monotonic(), data.decode()))
        if until(got):
            return got
    raise AssertionError(f"timed out; got {got}")


@pytest.mark.parametrize("abstract", [False, True])
def test_ready_watchdog_stall_and_stopping(tmp_path: Path, abstract: bool) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"hil-test-{os.getpid()}-{time.monotonic_ns()}"
        sock.bind("\0" + name)
        notify_socket = "@" + name
    else:
        notify_socket = str(tmp_path / "notify")
        sock.bind(notify_socket)
    notifier = SystemdNotifier({"NOTIFY_SOCKET": notify_socket, "WATCHDOG_USEC": "200000"})
    assert notifier.watchdog_enabled and notifier.watchdog_interval_s == pytest.approx(0.1)
    clock = MonotonicClock()
    rig = build_rig(load_config(ROOT / "deploy" / "beam-sim.toml"), clock=clock, seed=0)
    backend = StallingBackend(rig.backend)
    rig.backend = backend  # type: ignore[assignment]
    session = Session(rig, clock, RunOptions(seed=0, duration_s=30.0, checkpoints=False, resume=False),
                      notifier=notifier)  # fmt: skip
    thread = threading.Thread(target=session.run)
    thread.start()
    try:
        before = receive(sock, lambda g: sum("WATCHDOG=1" in m for _, m in g) >= 4, 10.0)
        backend.stall.set()
        # While the loop hangs in read() (0.6 s here: 12 periods, 6 watchdog intervals), nothing
        # may reach systemd's watchdog.
        during: list[str] = []
        deadline = time.monotonic() + 0.6
        sock.settimeout(0.05)
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                during.append(sock.recv(4096).decode())
        assert backend.stalled_at is not None, "the loop never reached the stalling read"
        assert not any("WATCHDOG=1" in m for m in during), during
        backend.resume.set()
        after = receive(sock, lambda g: sum("WATCHDOG=1" in m for _, m in g) >= 2, 5.0)
    finally:
        backend.resume.set()
        session.stop()
        thread.join(timeout=10.0)
    end = receive(sock, lambda g: any("STOPPING=1" in m for _, m in g), 5.0)
    sock.close()
    notifier.close()
    first = before[0][1]
    assert first.startswith("READY=1") and "STATUS=active" in first
    beats = [t for t, m in before if "WATCHDOG=1" in m]
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert all(0.05 <= g <= 0.3 for g in gaps), gaps  # about every 100 ms (every other 50 ms tick)
    assert any("WATCHDOG=1" in m for _, m in after)
    assert any(m.startswith("STOPPING=1") for _, m in end)


def test_outside_systemd_everything_is_a_no_op() -> None:
    n = SystemdNotifier({})
    assert not n.enabled and not n.watchdog_enabled
    assert n.ready() is False and n.watchdog() is False and n.stopping() is False


def test_watchdog_for_another_pid_is_not_ours(tmp_path: Path) -> None:
    n = SystemdNotifier(
        {"NOTIFY_SOCKET": str(tmp_path / "x"), "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}
    )
    assert n.enabled and not n.watchdog_enabled
    assert n.ready() is False and n.failures == 1  # nobody listens at that path: counted, not raised
    n.close()
