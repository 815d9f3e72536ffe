"""The gripper's serial ICD (docs/icd.md): frame encoding and a resynchronising decoder.

On the wire every frame is ``cobs_encode(payload + crc) + b"\\x00"`` where ``crc`` is the
CRC-16/CCITT-FALSE of ``payload``, little endian, and the payload is ``type uint8, seq uint8`` and
the fields of the type, little endian:

=========  ====  =========  ==================================================================
type       code  direction  fields
=========  ====  =========  ==================================================================
SENSORS    0x01  rig->host  slip_rate uint16 (0.01 mm/s), force uint16 (mN), finger_gap uint16
                            (0.01 mm), status uint8 (bit0 contact, bit1 sensor fault)
COMMAND    0x02  host->rig  motor_voltage int16 (mV), enable uint8
HEARTBEAT  0x03  rig->host  state uint8 (0 boot, 1 ready, 2 running, 3 fault, 4 estop),
                            fault_code uint8, uptime_ms uint32
=========  ====  =========  ==================================================================

``seq`` is a rolling counter per frame type (+1 mod 256); a receiver rejects a frame whose seq
equals that of the previous accepted frame of the same type (a repeated or stuck transmitter).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from typing import NamedTuple

from drivers.cobs import CobsError, cobs_decode, cobs_encode
from drivers.crc import crc16_ccitt_false

SENSORS = 0x01
SENSORS_PERIOD_S = 0.005
"""The rig sends a SENSORS frame every 5 ms (the ICD); its slip is the roller's travel over that interval."""
COMMAND = 0x02
HEARTBEAT = 0x03

HEARTBEAT_STATES = {0: "boot", 1: "ready", 2: "running", 3: "fault", 4: "estop"}
"""Heartbeat ``state`` values (as the beam's RIG_HEARTBEAT)."""

STATUS_CONTACT = 0x01
STATUS_SENSOR_FAULT = 0x02

# Payload layouts (after type and seq, which every frame starts with).
_SENSORS = struct.Struct("<BBHHHB")
_COMMAND = struct.Struct("<BBhB")
_HEARTBEAT = struct.Struct("<BBBBI")
_LAYOUT = {SENSORS: _SENSORS, COMMAND: _COMMAND, HEARTBEAT: _HEARTBEAT}
_CRC = struct.Struct("<H")

U16_MAX = 0xFFFF
U32_MAX = 0xFFFFFFFF
SLIP_MAX_MM_S = U16_MAX / 100.0
"""Largest slip rate the wire can carry, mm/s (uint16 in 0.01 mm/s)."""
FORCE_MAX_MN = float(U16_MAX)
"""Largest force the wire can carry, mN (uint16 in mN)."""
GAP_MAX_MM = U16_MAX / 100.0
"""Largest finger gap the wire can carry, mm (uint16 in 0.01 mm)."""
VOLTAGE_MIN_V = -32.768
VOLTAGE_MAX_V = 32.767
"""Motor voltage range of the wire, V (int16 in mV)."""

MAX_FRAME_BYTES = 256
"""Default cap on a buffered (still COBS-encoded) frame, bytes. The longest valid frame is 12 bytes
encoded; a stream that goes this long without a 0x00 is garbage, and capping it bounds memory."""


class SensorsFrame(NamedTuple):
    """SENSORS (0x01, rig->host, every 5 ms)."""

    seq: int
    slip_mm_s: float
    """Slip rate, mm/s (0.01 mm/s resolution)."""
    force_mN: float
    """Grip force, mN (1 mN resolution)."""
    gap_mm: float
    """Finger gap, mm (0.01 mm resolution)."""
    contact: bool
    """Status bit 0: the fingers touch the object."""
    sensor_fault: bool
    """Status bit 1: the rig's own sensor self-check failed."""


class CommandFrame(NamedTuple):
    """COMMAND (0x02, host->rig, every tick)."""

    seq: int
    motor_voltage_V: float
    """Motor voltage, V (1 mV resolution)."""
    enable: bool
    """False: the rig disables its motor amplifier."""


class HeartbeatFrame(NamedTuple):
    """HEARTBEAT (0x03, rig->host, every 100 ms)."""

    seq: int
    state: int
    """0 boot, 1 ready, 2 running, 3 fault, 4 estop (:data:`HEARTBEAT_STATES`)."""
    fault_code: int
    uptime_ms: int
    """Rig uptime, ms (wraps after ~49.7 days)."""


Frame = SensorsFrame | CommandFrame | HeartbeatFrame


def _raw(value: float, scale: float, lo: int, hi: int, name: str) -> int:
    """``value * scale`` rounded to the nearest integer and clamped into ``lo..hi``.

    Raises:
        ValueError: if ``value`` is NaN (there is no sensible integer for it).
    """
    x = float(value) * scale
    if math.isnan(x):
        raise ValueError(f"{name} is NaN")
    # Clamp before rounding: round(inf) would raise, and clamping an infinity is well defined.
    if x <= lo:
        return lo
    if x >= hi:
        return hi
    return min(max(round(x), lo), hi)


def encode_payload(frame: Frame) -> bytes:
    """The payload of ``frame`` (type, seq, fields; no CRC), values rounded and clamped.

    ``seq`` is taken mod 256 (a rolling counter).

    Raises:
        ValueError: if a value is NaN.
        TypeError: if ``frame`` is not one of the three frame types.
    """
    if not isinstance(frame, SensorsFrame | CommandFrame | HeartbeatFrame):
        raise TypeError(f"not a gripper frame: {frame!r}")
    seq = int(frame.seq) & 0xFF
    if isinstance(frame, SensorsFrame):
        status = (STATUS_CONTACT if frame.contact else 0) | (STATUS_SENSOR_FAULT if frame.sensor_fault else 0)
        return _SENSORS.pack(
            SENSORS,
            seq,
            _raw(frame.slip_mm_s, 100.0, 0, U16_MAX, "slip_mm_s"),
            _raw(frame.force_mN, 1.0, 0, U16_MAX, "force_mN"),
            _raw(frame.gap_mm, 100.0, 0, U16_MAX, "gap_mm"),
            status,
        )
    if isinstance(frame, CommandFrame):
        return _COMMAND.pack(
            COMMAND,
            seq,
            _raw(frame.motor_voltage_V, 1000.0, -0x8000, 0x7FFF, "motor_voltage_V"),
            1 if frame.enable else 0,
        )
    return _HEARTBEAT.pack(
        HEARTBEAT,
        seq,
        _raw(frame.state, 1.0, 0, 0xFF, "state"),
        _raw(frame.fault_code, 1.0, 0, 0xFF, "fault_code"),
        _raw(frame.uptime_ms, 1.0, 0, U32_MAX, "uptime_ms"),
    )


def encode_frame(frame: Frame) -> bytes:
    """The wire bytes of ``frame``: COBS(payload + CRC-16 little endian) + the 0x00 delimiter.

    Values are rounded to the field's resolution and clamped into its range (``inf`` becomes the
    field's limit); ``seq`` is taken mod 256.

    Raises:
        ValueError: if a value is NaN.
        TypeError: if ``frame`` is not a :class:`SensorsFrame`, :class:`CommandFrame` or
            :class:`HeartbeatFrame`.
    """
    payload = encode_payload(frame)
    return cobs_encode(payload + _CRC.pack(crc16_ccitt_false(payload))) + b"\x00"


def _parse(kind: int, payload: bytes) -> Frame:
    """The frame of a payload whose type and length have been checked."""
    if kind == SENSORS:
        _, seq, slip, force, gap, status = _SENSORS.unpack(payload)
        return SensorsFrame(
            seq,
            slip / 100.0,
            float(force),
            gap / 100.0,
            bool(status & STATUS_CONTACT),
            bool(status & STATUS_SENSOR_FAULT),
        )
    if kind == COMMAND:
        _, seq, mv, enable = _COMMAND.unpack(payload)
        # Any non-zero enable byte enables: the rig firmware tests the byte, not bit 0.
        return CommandFrame(seq, mv / 1000.0, enable != 0)
    _, seq, state, fault_code, uptime = _HEARTBEAT.unpack(payload)
    return HeartbeatFrame(seq, state, fault_code, uptime)


class FrameDecoder:
    """Turns a byte stream into frames, whatever it is cut into and whatever garbage it holds.

    Bytes are buffered up to the next 0x00; each delimited chunk is COBS-decoded, its CRC, type,
    length and seq checked, and either returned as a frame or counted in :attr:`rejected` (keys
    ``"cobs"``, ``"crc"``, ``"length"``, ``"type"``, ``"seq"``, ``"overflow"``) and dropped. After
    garbage the decoder is back in sync at the next 0x00. Empty chunks (two delimiters in a row, as
    a sender's leading sync byte makes) are skipped without counting. :meth:`feed` never raises.

    Args:
        max_frame_bytes: longest chunk buffered while waiting for a 0x00; beyond it the chunk is
            dropped, counted once as ``"overflow"``, and everything up to the next 0x00 discarded.
    """

    def __init__(self, *, max_frame_bytes: int = MAX_FRAME_BYTES) -> None:
        self.max_frame_bytes = max_frame_bytes
        self.rejected: Counter[str] = Counter()
        """Frames dropped, by reason."""
        self.accepted = 0
        """Frames returned by :meth:`feed` so far."""
        self._buf = bytearray()
        self._discarding = False  # overflowed: drop everything up to the next 0x00
        self._lenient = False  # the next chunk may be a cut-off tail: drop it silently if invalid
        self._last_seq: dict[int, int] = {}

    @property
    def pending_bytes(self) -> int:
        """Bytes buffered for the frame in progress (never more than ``max_frame_bytes``)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget the buffered partial frame and the last seq of each type (counts are kept).

        For a (re)opened port: the stream restarts at an arbitrary point, so the first chunk may be
        the tail of a frame cut in two. It is still decoded, but dropped without counting if
        invalid; and the rig's counters may have restarted, so any seq is accepted once.
        """
        self._buf.clear()
        self._discarding = False
        self._lenient = True
        self._last_seq.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume ``data`` (any length, any content); return the frames it completed, in order."""
        frames: list[Frame] = []
        chunk = bytes(data)
        start = 0
        while True:
            end = chunk.find(0, start)
            if end < 0:
                self._append(chunk, start, len(chunk))
                return frames
            self._append(chunk, start, end)
            if self._discarding:
                self._discarding = False
            elif self._buf:
                frame = self._decode(bytes(self._buf))
                if frame is not None:
                    frames.append(frame)
            # Whatever ended at this delimiter, the decoder is in sync from here on.
            self._lenient = False
            self._buf.clear()
            start = end + 1

    def _append(self, chunk: bytes, start: int, end: int) -> None:
        if self._discarding or start >= end:
            return
        if len(self._buf) + (end - start) > self.max_frame_bytes:
            self.rejected["overflow"] += 1
            self._buf.clear()
            self._discarding = True
            return
        self._buf += chunk[start:end]

    def _decode(self, encoded: bytes) -> Frame | None:
        reason, frame = self._check(encoded)
        if reason:
            if not self._lenient:
                self.rejected[reason] += 1
            return None
        return frame

    def _check(self, encoded: bytes) -> tuple[str, Frame | None]:
        """("", frame) for a valid chunk, else (reason, None); records the accepted seq."""
        try:
            decoded = cobs_decode(encoded)
        except CobsError:
            return "cobs", None
        if len(decoded) < 4:  # type, seq and the CRC at the very least
            return "length", None
        payload = decoded[:-2]
        if _CRC.unpack_from(decoded, len(payload))[0] != crc16_ccitt_false(payload):
            return "crc", None
        # Type and length are checked after the CRC: a frame that passes the CRC but has an unknown
        # type or the wrong length is a protocol mismatch (other firmware), not line noise.
        kind = payload[0]
        layout = _LAYOUT.get(kind)
        if layout is None:
            return "type", None
        if len(payload) != layout.size:
            return "length", None
        seq = payload[1]
        if self._last_seq.get(kind) == seq:
            return "seq", None
        self._last_seq[kind] = seq
        self.accepted += 1
        return "", _parse(kind, payload)


__all__ = [
    "COMMAND",
    "FORCE_MAX_MN",
    "GAP_MAX_MM",
    "HEARTBEAT",
    "HEARTBEAT_STATES",
    "MAX_FRAME_BYTES",
    "SENSORS",
    "SLIP_MAX_MM_S",
    "VOLTAGE_MAX_V",
    "VOLTAGE_MIN_V",
    "CommandFrame",
    "Frame",
    "FrameDecoder",
    "HeartbeatFrame",
    "SensorsFrame",
    "encode_frame",
    "encode_payload",
]
