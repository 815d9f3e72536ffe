"""The wire side of the emulated rigs: the beam's CAN frames and the gripper's serial frames.

A link turns the firmware's sensor samples into the ICD's frames (docs/icd.md), sends the
heartbeat, and hands the firmware every valid command it receives (on its own receiver thread, so a
command acts on the simulation the moment it arrives, as on firmware with a receive interrupt).
"""

from __future__ import annotations

import abc
import contextlib
import math
import os
import select
import threading
import tty
from pathlib import Path
from typing import Any, Protocol

import can

from drivers.can.codec import CanFrameCodec
from drivers.cobs import cobs_decode, cobs_encode
from drivers.serial.protocol import (
    SENSORS_PERIOD_S,
    CommandFrame,
    FrameDecoder,
    HeartbeatFrame,
    SensorsFrame,
    encode_frame,
)
from hil.core.clock import Clock
from sim_backends.emulator.firmware import Firmware

RECV_POLL_S = 0.05  # receiver threads wake this often to notice a stop


class FrameBus(Protocol):
    """What a CAN link needs of a bus: python-can's ``Bus`` or :class:`SlcanPtyDevice`."""

    def send(self, msg: can.Message) -> Any: ...

    def recv(self, timeout: float) -> can.Message | None: ...


class Link(abc.ABC):
    """One rig's wire: periodic sensor frames, heartbeats, and a receiver thread for commands."""

    sensor_period_s: float
    heartbeat_period_s = 0.1

    def __init__(self, firmware: Firmware, clock: Clock) -> None:
        self.firmware = firmware
        self.clock = clock
        self.echo = False
        """Answer every valid command with a sensor frame at once (and send no periodic ones): the
        round-trip benchmark's firmware."""
        self._tx_lock = threading.Lock()  # the receiver thread sends too when echoing
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._receive_loop, name=f"{type(self).__name__}-rx", daemon=True
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            self.receive_once(RECV_POLL_S)

    @abc.abstractmethod
    def receive_once(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for command frames and apply the valid ones."""

    def send_sensors(self, now: float) -> None:
        """Sample the rig and send one sensor frame (subject to the firmware's wire faults)."""
        with self._tx_lock:
            self._send_sensors(now)

    @abc.abstractmethod
    def _send_sensors(self, now: float) -> None: ...

    def _commanded(self, now: float) -> None:
        if self.echo:
            self.send_sensors(now)

    @abc.abstractmethod
    def send_heartbeat(self, now: float) -> None: ...

    def stats(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        self.stop()


# -- the beam over CAN -----------------------------------------------------------------------------
class BeamCanLink(Link):
    """The beam's firmware on CAN: BEAM_SENSORS every 10 ms, RIG_HEARTBEAT every 100 ms, BEAM_COMMAND in."""

    sensor_period_s = 0.010

    def __init__(self, firmware: Firmware, clock: Clock, bus: FrameBus, codec: CanFrameCodec) -> None:
        super().__init__(firmware, clock)
        self.bus = bus
        self.codec = codec
        self._command_id = codec.db.get_message_by_name("BEAM_COMMAND").frame_id
        self.send_errors = 0

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            self.send_errors += 1

    def _send_sensors(self, now: float) -> None:
        fw = self.firmware
        fate = fw.frame_fate(now)
        reading = fw.sample(now)
        x, th, left, right = (float(v) for v in reading.values[:4])
        sensor_fault = not (math.isfinite(x) and math.isfinite(th))
        status = (1 if left > 0.5 else 0) | (2 if right > 0.5 else 0) | (4 if sensor_fault else 0)
        msg = self.codec.encode(
            "BEAM_SENSORS",
            {
                "ball_position": x if math.isfinite(x) else 0.0,
                "beam_angle": th if math.isfinite(th) else 0.0,
                "status": status,
            },
        )
        fw.stats.sensor_frames += 1
        if fate == "lose":
            fw.stats.frames_lost += 1
            return
        if fate == "corrupt":
            fw.stats.frames_corrupted += 1
            data = bytearray(msg.data)
            data[7] ^= 0x5A
            msg.data = data
        self._send(msg)
        if fate == "repeat":
            fw.stats.frames_repeated += 1
            self._send(msg)

    def send_heartbeat(self, now: float) -> None:
        fw = self.firmware
        fw.stats.heartbeats += 1
        uptime_ms = int(fw.elapsed(now) * 1000) & 0xFFFFFFFF
        with self._tx_lock:
            self._send(
                self.codec.encode(
                    "RIG_HEARTBEAT", {"state": fw.state, "fault_code": fw.fault_code, "uptime_ms": uptime_ms}
                )
            )

    def receive_once(self, timeout_s: float) -> None:
        try:
            msg = self.bus.recv(timeout_s)
        except can.CanError:
            return
        if msg is None or msg.arbitration_id != self._command_id or msg.is_error_frame:
            return  # our own frames looped back (udp_multicast), other nodes' traffic
        decoded = self.codec.decode(msg)
        if decoded is None:
            self.firmware.on_rejected()
            return
        now = self.clock.now()
        self.firmware.on_command(decoded.signals["motor_voltage"], bool(decoded.raw.get("enable", 0)), now)
        self._commanded(now)

    def stats(self) -> dict[str, Any]:
        return {"rejected": dict(self.codec.rejected), "send_errors": self.send_errors}


# -- the gripper over serial -----------------------------------------------------------------------
class SerialPort(abc.ABC):
    """A byte pipe to the host: a pty the emulator owns, or a real serial port."""

    path: str

    @abc.abstractmethod
    def write(self, data: bytes) -> bool: ...

    @abc.abstractmethod
    def read(self, timeout_s: float) -> bytes: ...

    def unplug(self) -> None:  # noqa: B027 (only a pty can be pulled out; other ports ignore it)
        """Disappear like a USB adapter pulled out (ptys only)."""

    def replug(self) -> None:  # noqa: B027
        """Come back under the same name (ptys only)."""

    @abc.abstractmethod
    def close(self) -> None: ...


class PtyPort(SerialPort):
    """A pseudo-terminal in raw mode; the host opens :attr:`path` (or the symlink ``link``)."""

    def __init__(self, link: Path | None = None) -> None:
        self.link = link
        self._lock = threading.Lock()
        self._master = self._slave = -1
        self.dropped = 0
        self._make()

    def _make(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.path)
            tmp.replace(self.link)  # atomic: the host never sees the name missing mid-swap

    def write(self, data: bytes) -> bool:
        with self._lock:
            if self._master < 0:
                return False
            try:
                os.write(self._master, data)
            except (BlockingIOError, OSError):
                self.dropped += 1  # the host does not read and the pty buffer is full
                return False
            return True

    def read(self, timeout_s: float) -> bytes:
        master = self._master
        if master < 0:
            self._wait(timeout_s)
            return b""
        try:
            ready, _, _ = select.select([master], [], [], timeout_s)
            if not ready:
                return b""
            return os.read(master, 4096)
        except (BlockingIOError, OSError, ValueError):
            return b""

    def _wait(self, timeout_s: float) -> None:
        threading.Event().wait(timeout_s)

    def unplug(self) -> None:
        with self._lock:
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._master = self._slave = -1
            if self.link is not None:
                self.link.unlink(missing_ok=True)

    def replug(self) -> None:
        with self._lock:
            if self._master < 0:
                self._make()

    def close(self) -> None:
        self.unplug()


class DevicePort(SerialPort):
    """A real serial device (the emulator on a second machine or a USB-serial loop)."""

    def __init__(self, path: str, baudrate: int = 115_200) -> None:
        import serial

        self.path = path
        self._port = serial.Serial(path, baudrate=baudrate, timeout=0)

    def write(self, data: bytes) -> bool:
        import serial

        try:
            self._port.write(data)
        except serial.SerialException:
            return False
        return True

    def read(self, timeout_s: float) -> bytes:
        import serial

        self._port.timeout = timeout_s
        try:
            return self._port.read(max(1, self._port.in_waiting))
        except serial.SerialException:
            return b""

    def close(self) -> None:
        self._port.close()


class GripperSerialLink(Link):
    """The gripper's firmware on serial: SENSORS every 5 ms, HEARTBEAT every 100 ms, COMMAND in."""

    sensor_period_s = SENSORS_PERIOD_S

    def __init__(self, firmware: Firmware, clock: Clock, port: SerialPort) -> None:
        super().__init__(firmware, clock)
        self.port = port
        self.decoder = FrameDecoder()
        self._seq = {SensorsFrame: 0, HeartbeatFrame: 0}
        self._rejected_seen = 0

    def _next_seq(self, kind: type) -> int:
        self._seq[kind] = (self._seq[kind] + 1) & 0xFF
        return self._seq[kind]

    def _send_sensors(self, now: float) -> None:
        fw = self.firmware
        fate = fw.frame_fate(now)
        reading = fw.sample(now)
        slip, force, gap, contact = (float(v) for v in reading.values[:4])
        sensor_fault = not all(math.isfinite(v) for v in (slip, force, gap))
        frame = SensorsFrame(
            self._next_seq(SensorsFrame),
            slip if math.isfinite(slip) else 0.0,
            force if math.isfinite(force) else 0.0,
            gap if math.isfinite(gap) else 0.0,
            contact > 0.5,
            sensor_fault,
        )
        wire = encode_frame(frame)
        fw.stats.sensor_frames += 1
        if fate == "lose":
            fw.stats.frames_lost += 1
            return
        if fate == "corrupt":
            fw.stats.frames_corrupted += 1
            decoded = bytearray(cobs_decode(wire[:-1]))
            decoded[-1] ^= 0x5A  # the CRC's high byte
            wire = cobs_encode(bytes(decoded)) + b"\x00"
        self.port.write(wire)
        if fate == "repeat":
            fw.stats.frames_repeated += 1
            self.port.write(wire)

    def send_heartbeat(self, now: float) -> None:
        fw = self.firmware
        fw.stats.heartbeats += 1
        uptime_ms = int(fw.elapsed(now) * 1000) & 0xFFFFFFFF
        with self._tx_lock:
            frame = HeartbeatFrame(self._next_seq(HeartbeatFrame), fw.state, fw.fault_code, uptime_ms)
            self.port.write(encode_frame(frame))

    def receive_once(self, timeout_s: float) -> None:
        data = self.port.read(timeout_s)
        if not data:
            return
        now = self.clock.now()
        for frame in self.decoder.feed(data):
            if isinstance(frame, CommandFrame):
                self.firmware.on_command(frame.motor_voltage_V, frame.enable, now)
                self._commanded(now)
        rejected = sum(self.decoder.rejected.values())
        for _ in range(rejected - self._rejected_seen):
            self.firmware.on_rejected()
        self._rejected_seen = rejected

    def stats(self) -> dict[str, Any]:
        return {"rejected": dict(self.decoder.rejected), "dropped": getattr(self.port, "dropped", 0)}

    def close(self) -> None:
        super().close()
        self.port.close()
