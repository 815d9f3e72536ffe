"""The serial backend over REAL pseudo-terminals: the test plays the rig on the pty's master side.

No mocks of pyserial and no fixed sleeps: every wait polls a condition with a bounded timeout. A
pty whose master closes gives EIO on the slave (the backend's end), which is how a vanished port is
simulated; "it comes back" is a symlink re-pointed to a fresh pty.
"""

from __future__ import annotations

import math
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cobs import cobs_encode
from drivers.crc import crc16_ccitt_false
from drivers.serial import SerialBackend, create_serial_backend
from drivers.serial.protocol import (
    CommandFrame,
    Frame,
    FrameDecoder,
    HeartbeatFrame,
    SensorsFrame,
    encode_frame,
    encode_payload,
)
from hil.common.errors import BackendError
from hil.config import config_from_dict
from hil.config.drivers import SerialBackendConfig
from hil.core.backend import Command, create_backend, resolve_backend
from hil.core.clock import MonotonicClock, VirtualClock
from sim_backends.gripper import SENSOR_NAMES as SIM_SENSOR_NAMES

TIMEOUT_S = 3.0


def wait_until(predicate: Callable[[], Any], timeout_s: float = TIMEOUT_S, what: str = "condition") -> Any:
    """Poll ``predicate`` every 2 ms until it is truthy; its value, or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.002)  # a short poll interval, not a wait for anything in particular


class Rig:
    """The rig's end of a pty: writes frames to the master, decodes what the host wrote."""

    def __init__(self, link: Path) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # bytes pass unchanged, no echo (pyserial sets raw again on open)
        # The test keeps the slave open too, so that the master never reads EIO while the backend
        # has its end closed (between reconnects).
        self.path = os.ttyname(self.slave)
        self.decoder = FrameDecoder()
        self.seq: dict[type, int] = {}
        self.received: list[Frame] = []
        self.closed = False
        # The backend opens a symlink, as it would a udev one: "plugged in" points it here
        # (atomically); "unplugged" removes it before the pty goes. A backend retrying a bare
        # /dev/pts/N could otherwise open a pty that another process got with the same number.
        self.link = link
        tmp = link.with_name(link.name + ".new")
        tmp.symlink_to(self.path)
        os.replace(tmp, link)

    def send(self, frame: Frame) -> None:
        os.write(self.master, encode_frame(frame))

    def _next_seq(self, kind: type) -> int:
        seq = self.seq.get(kind, -1) + 1
        self.seq[kind] = seq
        return seq & 0xFF

    def sensors(
        self,
        slip: float = 0.0,
        force: float = 0.0,
        gap: float = 0.0,
        contact: bool = False,
        fault: bool = False,
    ) -> SensorsFrame:
        frame = SensorsFrame(self._next_seq(SensorsFrame), slip, force, gap, contact, fault)
        self.send(frame)
        return frame

    def heartbeat(self, state: int, fault_code: int = 0, uptime_ms: int = 0) -> HeartbeatFrame:
        frame = HeartbeatFrame(self._next_seq(HeartbeatFrame), state, fault_code, uptime_ms)
        self.send(frame)
        return frame

    def commands(self) -> list[CommandFrame]:
        """Every COMMAND frame the host has written so far (reads what is waiting, never blocks)."""
        while select.select([self.master], [], [], 0)[0]:
            self.received += self.decoder.feed(os.read(self.master, 4096))
        return [f for f in self.received if isinstance(f, CommandFrame)]

    def close(self) -> None:
        """Unplug: the symlink goes (if it is still ours), then the pty (the backend's end gets EIO)."""
        if not self.closed:
            self.closed = True
            if self.link.is_symlink() and os.readlink(self.link) == self.path:
                self.link.unlink()
            os.close(self.master)
            os.close(self.slave)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path / "hil-gripper")
    yield r
    r.close()


def make_config(port: str | Path, **backend: Any) -> SerialBackendConfig:
    """A gripper rig config with a serial backend, through the real config builder."""
    table = {"kind": "serial", "port": str(port), "reconnect_backoff_s": [0.005, 0.04], **backend}
    config = config_from_dict({"rig": {"kind": "gripper", "id": "gripper-test"}, "backend": table})
    assert isinstance(config.backend, SerialBackendConfig)
    return config.backend


@pytest.fixture
def backends() -> Iterator[list[SerialBackend]]:
    """Backends to close at the end of the test, whatever happened (the leak fixture checks)."""
    made: list[SerialBackend] = []
    yield made
    for b in made:
        b.close()


def opened(backends: list[SerialBackend], port: str | Path, clock: Any = None, **cfg: Any) -> SerialBackend:
    backend = SerialBackend(make_config(port, **cfg), clock=clock or MonotonicClock())
    backends.append(backend)
    backend.open()
    return backend


def frames_rx(backend: SerialBackend, n: int) -> Callable[[], bool]:
    return lambda: backend.stats()["frames_rx"] >= n


# -- open, spec, factory -------------------------------------------------------------------------


def test_an_absent_device_is_a_link_fault_until_it_appears(tmp_path: Path, rig: Rig) -> None:
    """Unplugged at start: the backend opens with link_down (the loop sends the safe command) and
    connects when the device node appears (here: a udev-style symlink to the rig's pty)."""
    before = set(threading.enumerate())
    path = tmp_path / "gripper-not-plugged-in"
    backend = SerialBackend(make_config(path), clock=MonotonicClock())
    backend.open()
    try:
        assert not backend.link_up
        assert "link_down" in backend.read().faults
        assert "No such file" in backend.stats()["last_error"]
        path.symlink_to(rig.link)  # plugged in
        wait_until(lambda: backend.link_up, what="the backend to connect")
        rig.sensors(force=5.0)
        wait_until(frames_rx(backend, 1), what="a frame from the rig")
    finally:
        backend.close()
    assert set(threading.enumerate()) == before


def test_a_port_that_cannot_be_opened_for_another_reason_raises(tmp_path: Path) -> None:
    before = set(threading.enumerate())
    with pytest.raises(BackendError, match="cannot open") as info:
        SerialBackend(make_config("nonsense://x"), clock=MonotonicClock()).open()
    assert "\n" not in str(info.value)
    assert set(threading.enumerate()) == before


def test_spec_matches_the_gripper_simulator() -> None:
    backend = SerialBackend(
        make_config("/dev/null", voltage_min_V=-1.0, voltage_max_V=4.0), clock=VirtualClock()
    )
    spec = backend.spec
    assert tuple(s.name for s in spec.sensors) == SIM_SENSOR_NAMES
    assert [s.unit for s in spec.sensors] == ["mm/s", "mN", "mm", "1", "1", "1"]
    (motor,) = spec.actuators
    assert (motor.name, motor.unit, motor.lo, motor.hi, motor.safe) == (
        "motor_voltage_V",
        "V",
        -1.0,
        4.0,
        0.0,
    )


def test_registered_as_serial_backend(rig: Rig) -> None:
    assert resolve_backend("serial") is create_serial_backend
    backend = create_backend("serial", make_config(rig.link), clock=MonotonicClock(), seed=3)
    assert isinstance(backend, SerialBackend)
    with backend:
        assert backend.link_up
    assert not backend.link_up


def test_import_serial_inside_the_package_is_pyserial() -> None:
    import serial

    import drivers.serial.backend as backend_module

    assert backend_module.serial is serial
    assert hasattr(serial, "serial_for_url") and serial.VERSION.startswith("3.")
    assert not serial.__name__.startswith("drivers")


def test_read_and_write_before_open_raise() -> None:
    backend = SerialBackend(make_config("/dev/null"), clock=VirtualClock())
    with pytest.raises(BackendError):
        backend.read()
    with pytest.raises(BackendError):
        backend.write(Command(np.array([1.0])))
    backend.safe()  # no-op while not open


# -- receiving -------------------------------------------------------------------------------------


def test_sensors_received_with_values_and_units(rig: Rig, backends: list[SerialBackend]) -> None:
    backend = opened(backends, rig.link)
    first = backend.read()
    assert np.isnan(first.values[:4]).all() and np.isnan(first.values[5])
    assert first.values[4] == 0.0  # crush button not pressed
    assert first.frame_age_s == math.inf
    assert {"stale", "heartbeat_lost"} <= first.faults
    assert "link_down" not in first.faults

    rig.sensors(slip=12.34, force=1500.0, gap=61.5, contact=True)
    wait_until(frames_rx(backend, 1), what="a SENSORS frame")
    r = backend.read()
    np.testing.assert_array_equal(r.values[:5], [12.34, 1500.0, 61.5, 1.0, 0.0])
    assert math.isnan(r.values[5])  # dropped: not on the wire
    assert 0.0 <= r.frame_age_s < TIMEOUT_S
    assert "sensor_fault" not in r.faults

    rig.sensors(slip=0.5, force=0.0, gap=90.0, contact=False, fault=True)
    wait_until(frames_rx(backend, 2), what="a second SENSORS frame")
    backend.press_crush_button(True)
    r = backend.read()
    np.testing.assert_array_equal(r.values[:5], [0.5, 0.0, 90.0, 0.0, 1.0])
    assert "sensor_fault" in r.faults
    backend.press_crush_button(False)
    assert backend.read().values[4] == 0.0
    stats = backend.stats()
    assert stats["frames_rx"] == 2 and stats["rejected_crc"] == 0 and stats["link"] == "up"


def test_frame_age_and_stale_on_the_injected_clock(rig: Rig, backends: list[SerialBackend]) -> None:
    clock = VirtualClock(100.0)
    backend = opened(backends, rig.link, clock=clock, stale_after_s=0.025)
    rig.sensors(force=10.0)
    wait_until(frames_rx(backend, 1), what="a SENSORS frame")
    r = backend.read()
    assert r.t == 100.0
    assert r.frame_age_s == 0.0
    assert "stale" not in r.faults
    clock.advance(0.02)
    r = backend.read()
    assert r.frame_age_s == pytest.approx(0.02)
    assert "stale" not in r.faults
    clock.advance(0.01)
    r = backend.read()
    assert r.frame_age_s == pytest.approx(0.03)
    assert "stale" in r.faults
    assert r.values[1] == 10.0  # the last value is still reported, flagged stale
    rig.sensors(force=20.0)
    wait_until(frames_rx(backend, 2), what="a fresh SENSORS frame")
    r = backend.read()
    assert r.frame_age_s == 0.0 and "stale" not in r.faults and r.values[1] == 20.0


def test_heartbeat_states_and_heartbeat_lost(rig: Rig, backends: list[SerialBackend]) -> None:
    clock = VirtualClock(5.0)
    backend = opened(backends, rig.link, clock=clock, heartbeat_timeout_s=0.35)
    assert "heartbeat_lost" in backend.read().faults  # none yet: the rig's state is unknown
    assert backend.stats()["heartbeat_state"] == -1
    states = [(2, set()), (3, {"rig_fault"}), (4, {"rig_estop"}), (1, set())]
    for n, (state, expected) in enumerate(states, start=1):
        rig.heartbeat(state, fault_code=7 if state == 3 else 0, uptime_ms=1000 * state)
        wait_until(frames_rx(backend, n), what=f"heartbeat state {state}")
        faults = backend.read().faults
        assert faults & {"rig_fault", "rig_estop", "heartbeat_lost"} == expected, state
        assert backend.stats()["heartbeat_state"] == state
    assert backend.stats()["rig_uptime_ms"] == 1000
    clock.advance(0.35)
    assert "heartbeat_lost" not in backend.read().faults
    clock.advance(0.01)
    assert "heartbeat_lost" in backend.read().faults
    assert backend.stats()["heartbeat_state"] == 1  # the last state reported


def test_bad_frames_are_rejected_and_counted(rig: Rig, backends: list[SerialBackend]) -> None:
    clock = VirtualClock(0.0)
    backend = opened(backends, rig.link, clock=clock, stale_after_s=0.025)
    good = rig.sensors(force=100.0)
    wait_until(frames_rx(backend, 1), what="a SENSORS frame")
    assert "bus_error" not in backend.read().faults
    payload = encode_payload(good._replace(seq=9, force_mN=300.0))
    bad_crc = crc16_ccitt_false(payload) ^ 0x0400  # a flipped bit on the line
    os.write(rig.master, cobs_encode(payload + struct.pack("<H", bad_crc)) + b"\x00")
    os.write(rig.master, encode_frame(good._replace(force_mN=200.0)))  # repeated seq
    os.write(rig.master, b"\x99" * 300 + b"\x00")  # garbage with no delimiter for too long
    rig.sensors(force=400.0)
    wait_until(frames_rx(backend, 2), what="the valid frame after the bad ones")
    stats = backend.stats()
    assert (stats["rejected_crc"], stats["rejected_counter"], stats["rejected_overflow"]) == (1, 1, 1)
    assert stats["rejected_other"] == 1 and stats["bus_errors"] == 2
    r = backend.read()
    assert r.values[1] == 400.0
    assert "bus_error" in r.faults
    clock.advance(0.03)
    assert "bus_error" not in backend.read().faults


# -- sending ---------------------------------------------------------------------------------------


def test_commands_arrive_as_command_frames(rig: Rig, backends: list[SerialBackend]) -> None:
    backend = opened(backends, rig.link, voltage_min_V=-1.5, voltage_max_V=5.0)
    backend.write(Command(np.array([1.234]), enable=True))
    backend.write(Command(np.array([3.0]), enable=False))  # disabled: safe values, enable 0
    backend.write(Command(np.array([12.0])))  # clamped to voltage_max_V
    backend.write(Command(np.array([-9.0])))  # clamped to voltage_min_V
    backend.write(Command(np.array([math.nan])))  # never sent as such: the safe command instead
    backend.safe()
    got = wait_until(lambda: len(rig.commands()) >= 6 and rig.commands(), what="six COMMAND frames")
    assert got == [
        CommandFrame(0, 1.234, True),
        CommandFrame(1, 0.0, False),
        CommandFrame(2, 5.0, True),
        CommandFrame(3, -1.5, True),
        CommandFrame(4, 0.0, False),
        CommandFrame(5, 0.0, False),
    ]
    assert not rig.decoder.rejected  # including the leading delimiter of the first frame
    stats = backend.stats()
    assert (stats["frames_tx"], stats["tx_dropped"], stats["tx_nonfinite"]) == (6, 0, 1)
    backend.close()  # sends the safe command once more
    got = wait_until(lambda: len(rig.commands()) >= 7 and rig.commands(), what="the safe command of close()")
    assert got[6] == CommandFrame(6, 0.0, False)
    backend.close()
    backend.safe()  # both idempotent: nothing more is sent
    assert len(rig.commands()) == 7


def test_write_while_link_down_is_counted_not_raised(rig: Rig, backends: list[SerialBackend]) -> None:
    backend = opened(backends, rig.link)
    backend.write(Command(np.array([1.0])))
    wait_until(lambda: rig.commands(), what="a first command")
    rig.close()  # the rig vanishes: the backend's read gets EIO
    wait_until(lambda: "link_down" in backend.read().faults, what="link_down")
    dropped = backend.stats()["tx_dropped"]
    backend.write(Command(np.array([2.0])))
    backend.write(Command(np.array([2.5])))
    backend.safe()
    stats = backend.stats()
    assert stats["tx_dropped"] == dropped + 3
    assert stats["frames_tx"] == 1
    assert stats["link"] == "down" and stats["port_errors"] >= 1
    r = backend.read()  # read never raises either
    assert "link_down" in r.faults


def test_wedged_port_write_is_bounded_counted_and_the_port_cycled(
    rig: Rig, backends: list[SerialBackend]
) -> None:
    """A rig that stops reading: the OS output buffer fills; write() must neither raise nor block
    the loop for more than about WRITE_TIMEOUT_S, and the port is cycled."""
    backend = opened(backends, rig.link)
    worst_s = 0.0
    for _ in range(100_000):  # the pty's buffer takes a few thousand frames
        start = time.monotonic()
        backend.write(Command(np.array([1.0])))
        worst_s = max(worst_s, time.monotonic() - start)
        if backend.stats()["tx_dropped"]:
            break
    stats = backend.stats()
    assert stats["tx_dropped"] == 1 and "timeout" in str(stats["last_error"]).lower()
    assert worst_s < 0.5  # WRITE_TIMEOUT_S is 10 ms; generous for a loaded machine
    wait_until(lambda: backend.stats()["reconnects"] == 1 and backend.link_up, what="the port cycled")
    # The reopened port starts with an empty output queue: the new command goes through at once.
    backend.write(Command(np.array([2.5])))
    assert backend.stats()["tx_dropped"] == 1
    got = wait_until(
        lambda: (c := rig.commands()) and c[-1].motor_voltage_V == 2.5 and c, what="the new command"
    )
    assert got[-1].enable


# -- reconnecting ----------------------------------------------------------------------------------


def test_port_that_disappears_and_returns_is_reconnected(
    tmp_path: Path, backends: list[SerialBackend]
) -> None:
    link = tmp_path / "hil-gripper"
    old = Rig(link)
    new: Rig | None = None
    try:
        backend = opened(backends, link)
        old.heartbeat(2)
        last = old.sensors(force=111.0, contact=True)
        wait_until(frames_rx(backend, 2), what="frames from the first pty")
        backend.write(Command(np.array([1.0])))
        wait_until(lambda: old.commands(), what="a command on the first pty")

        old.close()  # unplugged
        wait_until(lambda: "link_down" in backend.read().faults, what="link_down")
        assert backend.stats()["reconnects"] == 0

        new = Rig(link)  # plugged in again: the symlink now points to a new pty
        wait_until(lambda: backend.stats()["reconnects"] == 1, what="the reconnect")
        assert "link_down" not in backend.read().faults

        # The rig restarted: its seq counters too. The same seq as the last frame before the
        # unplugging must be accepted (the decoder forgot it).
        new.seq = dict(old.seq)
        new.seq[SensorsFrame] -= 1
        rx = backend.stats()["frames_rx"]
        frame = new.sensors(force=222.0, gap=40.0)
        assert frame.seq == last.seq
        wait_until(frames_rx(backend, rx + 1), what="sensors from the new pty")
        r = backend.read()
        assert r.values[1] == 222.0 and r.values[2] == 40.0
        assert backend.stats()["rejected_counter"] == 0

        backend.write(Command(np.array([2.0])))
        got = wait_until(lambda: new.commands(), what="a command on the new pty")
        assert got[0].motor_voltage_V == 2.0 and got[0].enable
        assert not new.decoder.rejected
        stats = backend.stats()
        assert stats["reconnects"] == 1 and stats["link"] == "up"
        backend.close()
        assert not backend.link_up
    finally:
        old.close()
        if new is not None:
            new.close()


def test_close_while_reconnecting_and_reopen(rig: Rig, backends: list[SerialBackend]) -> None:
    before = set(threading.enumerate())
    backend = opened(backends, rig.link)
    assert len(set(threading.enumerate()) - before) == 1  # one receiver thread
    rig.close()
    wait_until(lambda: "link_down" in backend.read().faults, what="link_down")
    backend.close()  # the receiver is backing off between reopen attempts
    assert set(threading.enumerate()) == before
    with pytest.raises(BackendError):
        backend.read()
    backend.open()  # the device is still gone: open again, link down, reconnecting
    try:
        assert not backend.link_up and "link_down" in backend.read().faults
    finally:
        backend.close()
    assert set(threading.enumerate()) == before


def test_close_leaves_no_threads_and_backend_can_reopen(rig: Rig, backends: list[SerialBackend]) -> None:
    before = set(threading.enumerate())
    backend = opened(backends, rig.link)
    rig.sensors(force=5.0)
    wait_until(frames_rx(backend, 1), what="a SENSORS frame")
    backend.close()
    backend.close()
    assert set(threading.enumerate()) == before
    backend.open()
    rig.sensors(force=6.0)
    wait_until(lambda: backend.read().values[1] == 6.0, what="sensors after reopening")
    backend.close()
    assert set(threading.enumerate()) == before
