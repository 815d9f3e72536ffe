"""The links the wire rows break that no emulator plays: a host CAN controller that goes bus-off
(on python-can's ``virtual`` interface), the Zenoh router process (``hil router``), and a telemetry
subscriber through it.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from hil.experiments.faults.audit import ROOT

ENETDOWN_MSG = "[Errno 100] Network is down"
"""What SocketCAN's ``send``/``recv`` fail with while the interface is down (ENETDOWN)."""
CAN_ERR_BUSOFF_ID = 0x040
"""SocketCAN's error class of a bus-off (``CAN_ERR_BUSOFF`` in the error frame's id)."""


# -- the CAN controller that goes bus-off ----------------------------------------------------------
class BusOffController:
    """The host's CAN controller as python-can sees it, able to go bus-off: a bus factory for
    :class:`drivers.can.CanBackend` (its ``bus_factory`` hook) that opens :class:`BusOffVirtualBus`.

    This is a fault-injecting bus class on python-can's real ``virtual`` interface, not a real
    controller: there is no SocketCAN (no ``vcan``) here. It plays what SocketCAN shows a process
    when its controller goes bus-off and the interface goes down: one error frame of class
    ``CAN_ERR_BUSOFF`` (id 0x040) is delivered, then ``recv`` and ``send`` raise
    ``can.CanOperationError`` with ENETDOWN, and opening a new bus on it fails
    (``can.CanInitializationError``) until the controller is restarted
    (``ip link set can0 type can restart``, or ``restart-ms``); then it opens and works again.

    Why not slcan: python-can's ``slcan`` interface ignores an adapter's error replies (BELL) and
    status flags, so an slcan adapter cannot show a bus-off to python-can at all; the real wire
    rows (frame loss, unplug) use the ptys instead.
    """

    def __init__(self) -> None:
        self.off = threading.Event()
        self.opens = 0
        self.refused = 0
        self.send_refused = 0
        self.recv_refused = 0
        self.current: BusOffVirtualBus | None = None
        self._lock = threading.Lock()

    def __call__(self, *, interface: str, channel: str, **kwargs: Any) -> can.BusABC:
        if interface != "virtual":
            raise can.CanInitializationError(f"bus-off row: expected the virtual interface, got {interface}")
        if self.off.is_set():
            self.refused += 1
            raise can.CanInitializationError(f"{channel}: controller bus-off: {ENETDOWN_MSG}")
        kwargs.pop("bitrate", None)
        bus = BusOffVirtualBus(channel, self, **kwargs)
        with self._lock:
            self.opens += 1
            self.current = bus
        return bus

    def bus_off(self) -> None:
        """The controller goes bus-off now: the error frame first, then the interface is down."""
        with self._lock:
            bus = self.current
        if bus is not None:
            bus.pending_error = can.Message(
                arbitration_id=CAN_ERR_BUSOFF_ID, is_error_frame=True, data=bytes(8), timestamp=time.time()
            )
        self.off.set()

    def restart(self) -> None:
        """The controller is restarted: buses open again."""
        self.off.clear()


class BusOffVirtualBus(VirtualBus):
    """A python-can ``virtual`` bus behind a :class:`BusOffController` (see there)."""

    def __init__(self, channel: str, controller: BusOffController, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self.controller = controller
        self.pending_error: can.Message | None = None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.pending_error is not None:
            msg, self.pending_error = self.pending_error, None
            return msg, False
        if self.controller.off.is_set():
            self.controller.recv_refused += 1
            raise can.CanOperationError(f"Error receiving: {ENETDOWN_MSG}")
        return super()._recv_internal(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.controller.off.is_set():
            self.controller.send_refused += 1
            raise can.CanOperationError(f"Failed to transmit: {ENETDOWN_MSG}")
        super().send(msg, timeout)


# -- the Zenoh router and a subscriber through it --------------------------------------------------
class RouterProcess:
    """``hil router`` (``python -m hil.telemetry.router``) on one endpoint, in its own process."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc: subprocess.Popen[bytes] | None = None
        self.stderr = ""

    def start(self, timeout_s: float) -> bool:
        """Start it and wait (at most ``timeout_s``, s) for its "listening" line; False if it failed."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil.telemetry.router", "--listen", self.endpoint],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        os.set_blocking(fd, False)
        deadline = time.monotonic() + timeout_s
        buffer = b""
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while (left := deadline - time.monotonic()) > 0:
                if not sel.select(left):
                    continue
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                buffer += chunk
                if b"hil router: listening" in buffer:
                    return True
        self.kill()
        return False

    def kill(self) -> None:
        """SIGKILL: the router is gone at once, without closing its sessions."""
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        if proc.stderr is not None:
            with contextlib.suppress(OSError, ValueError):
                self.stderr = proc.stderr.read().decode(errors="replace")[-500:]
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
        self.proc = None


class Subscriber:
    """A Zenoh client session through the router, counting ``hil/<rig>/telemetry`` samples."""

    def __init__(self, endpoint: str, rig_id: str) -> None:
        import json

        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.lock = threading.Lock()
        self.times: list[float] = []
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber(f"hil/{rig_id}/telemetry", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        with self.lock:
            self.times.append(time.monotonic())

    def since(self, t: float) -> int:
        with self.lock:
            return len(self.times) - bisect.bisect_left(self.times, t)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the OS picks it)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
