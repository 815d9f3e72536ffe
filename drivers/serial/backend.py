"""The gripper on a serial port (the gripper ICD, docs/icd.md) behind hil's backend contract.

Threads: the loop thread calls :meth:`SerialBackend.read` (returns at once, from a latest-value
cache) and :meth:`SerialBackend.write` (encodes and hands one COMMAND frame to the OS, never
waiting more than ``WRITE_TIMEOUT_S``). One receiver thread per open backend reads the port, feeds a
:class:`~drivers.serial.protocol.FrameDecoder` and stamps what it decodes with the injected clock;
when the port fails (unplugged adapter, a pty whose master closed, a udev symlink that points
nowhere) the same thread closes it, reports ``link_down`` and reopens the same path with
exponential back-off until it works again or :meth:`SerialBackend.close` is called.
"""

from __future__ import annotations

import contextlib
import errno
import math
import threading
from typing import TYPE_CHECKING

import numpy as np
import serial  # pyserial: an absolute import, so not this package (drivers.serial)

from drivers.serial.protocol import (
    FORCE_MAX_MN,
    GAP_MAX_MM,
    SLIP_MAX_MM_S,
    CommandFrame,
    FrameDecoder,
    HeartbeatFrame,
    SensorsFrame,
    encode_frame,
)
from hil.common.errors import BackendError
from hil.core.backend import Backend, BackendSpec, ChannelSpec, Command, Reading

if TYPE_CHECKING:
    from hil.config.drivers import SerialBackendConfig
    from hil.core.clock import Clock

READ_TIMEOUT_S = 0.02
"""pyserial read timeout of the receiver thread, s: how long it may take to notice a reopen request
where the port cannot cancel a read (``close`` cancels pending reads on POSIX ports)."""
WRITE_TIMEOUT_S = 0.01
"""Longest a ``write`` may wait for room in the OS output buffer, s. A 9-byte frame takes 0.8 ms at
115200 baud, so a port with no room for it for this long is wedged: the write is dropped and the
port cycled, and later writes are dropped at once while the link is down."""
JOIN_TIMEOUT_S = 2.0
"""How long ``close`` waits for the receiver thread, s (it normally ends within READ_TIMEOUT_S)."""

SENSOR_NAMES = ("slip_mm_s", "force_mN", "finger_gap_mm", "contact", "crush_button", "dropped")
"""The sensors of :class:`sim_backends.gripper.GripperSim`, in the same order."""
SLIP, FORCE, GAP, CONTACT, CRUSH, DROPPED = range(6)

RIG_FAULT_STATE = 3
RIG_ESTOP_STATE = 4

# Decoder rejections that mean bytes were mangled on the line (the serial analogue of CAN error
# frames), as opposed to well-formed frames that were refused (repeated seq, unknown type, length).
_CORRUPTION = ("cobs", "crc", "overflow")

# pyserial raises SerialException (an OSError) for I/O trouble; ValueError and TypeError come out of
# a port whose file descriptor was closed under a pending call. None of them may reach the loop.
_PORT_ERRORS = (OSError, ValueError, TypeError)


def _absent(exc: BaseException) -> bool:
    """True if opening failed because the device node is not there (an unplugged adapter, a udev
    symlink not yet made), as opposed to a bad URL, a bad setting or a missing permission."""
    if getattr(exc, "errno", None) in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return True
    return "No such file or directory" in str(exc)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class SerialBackend(Backend):
    """The gripper rig over pyserial, speaking the ICD of :mod:`drivers.serial.protocol`.

    Sensors (the same names, units and order as the gripper simulator): ``slip_mm_s`` (mm/s),
    ``force_mN`` (mN), ``finger_gap_mm`` (mm), ``contact`` (1, status bit 0), ``crush_button`` (1,
    the operator's button: not on the wire, set with :meth:`press_crush_button`), ``dropped`` (1, a
    simulation-only truth channel: always NaN here, the task infers a drop from the force). Sensor
    ranges are what the wire can carry. Actuator: ``motor_voltage_V`` in
    ``[config.voltage_min_V, config.voltage_max_V]``, safe 0 V.

    Args:
        config: the ``[backend]`` section (port, baud rate, staleness and heartbeat thresholds,
            reconnect back-off, voltage range).
        clock: the loop's clock; every received frame is stamped with ``clock.now()`` (s) and ages
            are measured on it.
        seed: unused (a real rig has no randomness); accepted for the factory signature.
    """

    def __init__(self, config: SerialBackendConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        self._seed = seed
        self.spec = BackendSpec(
            sensors=(
                ChannelSpec("slip_mm_s", "mm/s", 0.0, SLIP_MAX_MM_S),
                ChannelSpec("force_mN", "mN", 0.0, FORCE_MAX_MN),
                ChannelSpec("finger_gap_mm", "mm", 0.0, GAP_MAX_MM),
                ChannelSpec("contact", "1", 0.0, 1.0),
                ChannelSpec("crush_button", "1", 0.0, 1.0),
                ChannelSpec("dropped", "1", 0.0, 1.0),
            ),
            actuators=(ChannelSpec("motor_voltage_V", "V", config.voltage_min_V, config.voltage_max_V, 0.0),),
        )
        self._decoder = FrameDecoder()  # used by the receiver thread only
        # _lock guards the receive cache and rx counters (receiver thread vs. read()/stats());
        # _port_lock serialises writes with the receiver thread replacing or closing the port, and
        # guards the tx state.
        self._lock = threading.Lock()
        self._port_lock = threading.Lock()
        self._port: serial.Serial | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cycle = threading.Event()  # a write failed: the receiver should reopen the port
        self._opened = False
        self._crush = False
        # receive cache (under _lock)
        self._link_up = False
        self._sensors: SensorsFrame | None = None
        self._sensors_t = -math.inf
        self._heartbeat: HeartbeatFrame | None = None
        self._heartbeat_t = -math.inf
        self._corrupt_t = -math.inf
        self._frames_rx = 0
        self._rx_ignored = 0
        self._reconnects = 0
        self._port_errors = 0
        self._last_error = ""
        # transmit state (under _port_lock)
        self._seq = 0
        self._sync_tx = True
        self._frames_tx = 0
        self._tx_dropped = 0
        self._tx_nonfinite = 0

    # -- contract ------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port and start the receiver thread (no-op if already open).

        A device node that is not there yet (an unplugged adapter) is not an error: the backend
        opens with its link down and the receiver thread connects when the node appears.

        Raises:
            BackendError: if the port cannot be opened for any other reason (no permission, an
                invalid URL or baud rate); the message is one line naming the port.
        """
        if self._opened:
            return
        port: serial.Serial | None
        try:
            port = self._open_port()
        except _PORT_ERRORS as exc:
            if not _absent(exc):
                why = _one_line(exc)
                raise BackendError(f"serial backend: cannot open {self.config.port!r}: {why}") from exc
            # Not plugged in yet (no such device node): a link fault, not a failure to start. The
            # receiver thread opens it when it appears; until then read() reports link_down and
            # the loop sends the safe command (to nobody).
            port = None
            self._note_error(f"open: {_one_line(exc)}")
        self._decoder.reset()
        self._stop.clear()
        self._cycle.clear()
        with self._port_lock:
            self._port = port
            self._sync_tx = True
        with self._lock:
            self._link_up = port is not None
        self._thread = threading.Thread(
            target=self._receive, args=(port,), name=f"serial-rx {self.config.port}", daemon=True
        )
        self._opened = True
        self._thread.start()

    def read(self) -> Reading:
        """The latest sensor values, without blocking.

        ``values`` are NaN for sensors never received (and always for ``dropped``);
        ``frame_age_s`` is the age of the newest SENSORS frame on the injected clock (inf before the
        first); ``faults`` holds ``stale`` (no SENSORS frame within ``config.stale_after_s``),
        ``link_down`` (port failed, reconnecting), ``heartbeat_lost`` (no HEARTBEAT within
        ``config.heartbeat_timeout_s``, or none yet), ``rig_fault`` / ``rig_estop`` (last heartbeat
        state 3 / 4), ``sensor_fault`` (status bit 1 of the last SENSORS frame), ``bus_error``
        (a corrupted frame, bad COBS or CRC or an overflow, within the last ``stale_after_s``).

        Raises:
            BackendError: if the backend is not open (a programming error, not transport trouble).
        """
        if not self._opened:
            raise BackendError(f"serial backend {self.config.port!r}: read() while not open")
        now = self._clock.now()
        with self._lock:
            sensors, sensors_t = self._sensors, self._sensors_t
            heartbeat, heartbeat_t = self._heartbeat, self._heartbeat_t
            link_up, corrupt_t = self._link_up, self._corrupt_t
        cfg = self.config
        values = np.full(len(SENSOR_NAMES), math.nan)
        faults: set[str] = set()
        if sensors is not None:
            values[SLIP] = sensors.slip_mm_s
            values[FORCE] = sensors.force_mN
            values[GAP] = sensors.gap_mm
            values[CONTACT] = 1.0 if sensors.contact else 0.0
            if sensors.sensor_fault:
                faults.add("sensor_fault")
            age = now - sensors_t
        else:
            age = math.inf
        values[CRUSH] = 1.0 if self._crush else 0.0
        if not age <= cfg.stale_after_s:
            faults.add("stale")
        if not link_up:
            faults.add("link_down")
        # No heartbeat yet counts as lost: until the rig has said it runs, its state is unknown.
        if heartbeat is None or not now - heartbeat_t <= cfg.heartbeat_timeout_s:
            faults.add("heartbeat_lost")
        if heartbeat is not None:
            # The last state the rig reported stands until it reports another, even if the
            # heartbeat is lost since: a rig last seen in fault is not assumed to have recovered.
            if heartbeat.state == RIG_FAULT_STATE:
                faults.add("rig_fault")
            elif heartbeat.state == RIG_ESTOP_STATE:
                faults.add("rig_estop")
        if now - corrupt_t <= cfg.stale_after_s:
            faults.add("bus_error")
        return Reading(now, values, age, frozenset(faults))

    def write(self, command: Command) -> None:
        """Send ``command`` as one COMMAND frame (rolling seq).

        The voltage is clamped into ``[voltage_min_V, voltage_max_V]``; ``enable=False`` sends the
        safe voltage (0 V) with enable 0; a non-finite voltage is replaced by that safe command and
        counted (``tx_nonfinite``): the rig must never be left on the previous command. While the
        link is down, or if the port refuses the frame, it is dropped and counted (``tx_dropped``);
        transport trouble never raises here.

        Raises:
            BackendError: if the backend is not open (a programming error, not transport trouble).
        """
        if not self._opened:
            raise BackendError(f"serial backend {self.config.port!r}: write() while not open")
        self._send(command)

    def safe(self) -> None:
        """Send one safe command (0 V, enable 0); a no-op while the backend is not open."""
        if self._opened:
            self._send(self.spec.safe_command())

    def close(self) -> None:
        """Send the safe command, stop the receiver thread and close the port (idempotent)."""
        if not self._opened:
            return
        try:
            self.safe()
        finally:
            self._stop.set()
            with self._port_lock:
                if self._port is not None:
                    self._cancel_read(self._port)
            if self._thread is not None:
                self._thread.join(JOIN_TIMEOUT_S)
                self._thread = None
            with self._port_lock:
                port, self._port = self._port, None
            if port is not None:
                self._close_port(port)
            with self._lock:
                self._link_up = False
            self._opened = False

    # -- gripper extras ------------------------------------------------------------------------
    def press_crush_button(self, pressed: bool) -> None:
        """Set the operator's crush button (sensor ``crush_button``: 1.0 while pressed, else 0.0)."""
        self._crush = bool(pressed)

    @property
    def link_up(self) -> bool:
        """True while the port is open and has not failed."""
        with self._lock:
            return self._link_up

    def stats(self) -> dict[str, int | float | str]:
        """Counters and link state, for telemetry (safe to call from any thread).

        ``frames_rx`` counts decoded frames; ``rejected_counter`` frames with a repeated seq;
        ``rejected_other`` bad COBS, bad length, unknown type and overflowing garbage together (each
        also under its own key); ``bus_errors`` corrupted frames (bad COBS or CRC, overflow);
        ``port_errors`` port failures; ``reconnects`` successful reopens; ``heartbeat_state`` the
        last heartbeat state (-1 before the first).
        """
        rejected = self._decoder.rejected
        cobs, crc, length, kind, seq, overflow = (
            rejected[k] for k in ("cobs", "crc", "length", "type", "seq", "overflow")
        )
        with self._lock:
            heartbeat = self._heartbeat
            out: dict[str, int | float | str] = {
                "frames_rx": self._frames_rx,
                "rx_ignored": self._rx_ignored,
                "reconnects": self._reconnects,
                "port_errors": self._port_errors,
                "link": "up" if self._link_up else "down",
                "last_error": self._last_error,
            }
        with self._port_lock:
            out.update(
                frames_tx=self._frames_tx, tx_dropped=self._tx_dropped, tx_nonfinite=self._tx_nonfinite
            )
        out.update(
            rejected_crc=crc,
            rejected_counter=seq,
            rejected_other=cobs + length + kind + overflow,
            rejected_cobs=cobs,
            rejected_length=length,
            rejected_type=kind,
            rejected_overflow=overflow,
            bus_errors=cobs + crc + overflow,
            heartbeat_state=heartbeat.state if heartbeat is not None else -1,
            heartbeat_fault_code=heartbeat.fault_code if heartbeat is not None else -1,
            rig_uptime_ms=heartbeat.uptime_ms if heartbeat is not None else -1,
            port=self.config.port,
        )
        return out

    # -- transmit ------------------------------------------------------------------------------
    def _send(self, command: Command) -> None:
        cfg = self.config
        safe_V = self.spec.actuators[0].safe
        enable = bool(command.enable)
        u = float(command.values[0]) if len(command.values) else math.nan
        with self._port_lock:
            if not enable:
                u = safe_V
            elif not math.isfinite(u):
                self._tx_nonfinite += 1
                u, enable = safe_V, False
            else:
                u = min(max(u, cfg.voltage_min_V), cfg.voltage_max_V)
            port = self._port
            if port is None:
                self._tx_dropped += 1
                return
            frame = encode_frame(CommandFrame(self._seq, u, enable))
            # The seq moves on with every attempt: a frame that may have partly left must not be
            # followed by one the rig would take for a repeat.
            self._seq = (self._seq + 1) & 0xFF
            if self._sync_tx:
                # A leading delimiter after each (re)open ends whatever partial frame the rig may
                # still hold (from a cut-off write or a previous host process): an empty frame,
                # which COBS receivers skip.
                frame = b"\x00" + frame
            try:
                n = port.write(frame)
            except _PORT_ERRORS as exc:  # SerialTimeoutException included: the port is wedged
                self._tx_dropped += 1
                self._sync_tx = True
                self._cycle.set()
                self._note_error(f"write: {_one_line(exc)}")
                return
            if n is not None and n < len(frame):
                self._tx_dropped += 1
                self._sync_tx = True
                return
            self._frames_tx += 1
            self._sync_tx = False

    # -- receive (receiver thread) -------------------------------------------------------------
    def _open_port(self) -> serial.Serial:
        port = serial.serial_for_url(
            self.config.port,
            baudrate=self.config.baudrate,
            timeout=READ_TIMEOUT_S,
            write_timeout=WRITE_TIMEOUT_S,
        )
        try:
            # Bytes that waited in the OS buffers have an unknown age: stamping received ones with
            # now() would pass old sensor values off as fresh, and queued commands (of a wedged
            # port, or a previous process) must not reach the rig late.
            port.reset_input_buffer()
            port.reset_output_buffer()
        except BaseException:
            self._close_port(port)
            raise
        return port

    @staticmethod
    def _close_port(port: serial.Serial) -> None:
        with contextlib.suppress(*_PORT_ERRORS):  # the device may be gone already: best effort
            port.close()

    @staticmethod
    def _cancel_read(port: serial.Serial) -> None:
        cancel = getattr(port, "cancel_read", None)  # POSIX ports only
        if cancel is not None:
            with contextlib.suppress(*_PORT_ERRORS):
                cancel()

    def _note_error(self, message: str) -> None:
        with self._lock:
            self._last_error = message

    def _drop_port(self, port: serial.Serial, why: str) -> None:
        """Close a failed port and report the link down (in this order: once ``link_down`` shows,
        the device is no longer held open)."""
        with self._port_lock:
            self._port = None
            self._sync_tx = True
        self._close_port(port)
        with self._lock:
            self._link_up = False
            self._port_errors += 1
            self._last_error = why

    def _receive(self, port: serial.Serial | None) -> None:
        first_s, longest_s = self.config.reconnect_backoff_s
        delay_s = first_s
        try:
            while not self._stop.is_set():
                if port is None:
                    if self._stop.wait(delay_s):
                        break
                    port = self._reopen()
                    # The back-off restarts only once the port has delivered data (below): a
                    # port that opens but then fails at once (wedged) is retried ever less often.
                    delay_s = min(2.0 * delay_s, longest_s)
                    continue
                if self._cycle.is_set():
                    self._cycle.clear()
                    self._drop_port(port, self._last_error or "write failed")
                    port = None
                    continue
                try:
                    data = port.read(port.in_waiting or 1)
                except _PORT_ERRORS as exc:
                    if self._stop.is_set():
                        break
                    self._drop_port(port, f"read: {_one_line(exc)}")
                    port = None
                    continue
                if data:
                    delay_s = first_s
                    self._ingest(data)
        finally:
            # However the thread ends, read() must not keep saying the link is up.
            with self._lock:
                self._link_up = False

    def _reopen(self) -> serial.Serial | None:
        try:
            port = self._open_port()
        except _PORT_ERRORS as exc:
            self._note_error(f"reopen: {_one_line(exc)}")
            return None
        # The rig may have restarted (its seq counters with it), and the stream restarts mid-frame.
        self._decoder.reset()
        with self._port_lock:
            if self._stop.is_set():  # close() is under way: it must not find a fresh port open
                self._close_port(port)
                return None
            self._port = port
            self._sync_tx = True
            # A write that failed on the old port must not make us drop this one.
            self._cycle.clear()
        with self._lock:
            self._link_up = True
            self._reconnects += 1
        return port

    def _ingest(self, data: bytes) -> None:
        rejected = self._decoder.rejected
        corrupt_before = sum(rejected[k] for k in _CORRUPTION)
        frames = self._decoder.feed(data)
        now = self._clock.now()
        corrupted = sum(rejected[k] for k in _CORRUPTION) > corrupt_before
        if not frames and not corrupted:
            return
        with self._lock:
            if corrupted:
                self._corrupt_t = now
            for frame in frames:
                self._frames_rx += 1
                if isinstance(frame, SensorsFrame):
                    self._sensors, self._sensors_t = frame, now
                elif isinstance(frame, HeartbeatFrame):
                    self._heartbeat, self._heartbeat_t = frame, now
                else:
                    # A COMMAND from the rig side: our own frames echoed back (a tty not in raw
                    # mode, a loopback); never a sensor value.
                    self._rx_ignored += 1


def create_serial_backend(config: SerialBackendConfig, *, clock: Clock, seed: int = 0) -> SerialBackend:
    """Factory registered as ``"serial"`` in :data:`hil.core.backend.BACKENDS` (the port is opened by
    :meth:`SerialBackend.open`, not here)."""
    return SerialBackend(config, clock=clock, seed=seed)


__all__ = ["SENSOR_NAMES", "SerialBackend", "create_serial_backend"]
