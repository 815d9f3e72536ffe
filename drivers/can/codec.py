"""Frames of a DBC <-> physical signal values, with the beam ICD's rolling counter and CRC.

The ICD (docs/icd.md) protects every rig frame that carries a ``counter`` and a ``crc``
signal: the counter goes +1 mod 16 per frame, and the crc is CRC-8/SAE-J1850 over bytes 0-6 (the crc
itself sits in byte 7). :class:`CanFrameCodec` fills both on :meth:`~CanFrameCodec.encode` and checks
both on :meth:`~CanFrameCodec.decode`, which never raises: whatever arrives on a bus is either a
:class:`DecodedFrame` or ``None`` with the reason counted in :attr:`CanFrameCodec.rejected`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple, cast

import can
import cantools.database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal

from drivers.crc import crc8_sae_j1850
from hil.common.errors import BackendError

# Bytes the CRC covers (docs/icd.md: "over bytes 0-6"); the crc signal must be the byte after them.
CRC_COVERED_BYTES = 7

REJECT_REASONS: tuple[str, ...] = ("crc", "counter", "length", "unknown_id", "malformed")
"""Keys of :attr:`CanFrameCodec.rejected`."""


class DecodedFrame(NamedTuple):
    """One accepted frame.

    Attributes:
        name: DBC message name (``BEAM_SENSORS``).
        frame_id: CAN arbitration id (``0x110``).
        signals: physical value of every signal (factor and offset applied; choices NOT decoded,
            so ``state`` is 4, not ``"estop"``), in the DBC signal's unit.
        raw: the unscaled integer of every signal (for status bits).
    """

    name: str
    frame_id: int
    signals: dict[str, float]
    raw: dict[str, int]


def _raw_limits(signal: DbcSignal) -> tuple[int, int]:
    """Smallest and largest raw integer that fits the signal's bits."""
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def _physical_limits(signal: DbcSignal) -> tuple[float, float]:
    """[lo, hi] a physical value is clamped into: the DBC's [min, max], within what the bits hold."""
    raw_lo, raw_hi = _raw_limits(signal)
    a = raw_lo * signal.scale + signal.offset
    b = raw_hi * signal.scale + signal.offset
    lo, hi = min(a, b), max(a, b)
    if signal.minimum is not None:
        lo = max(lo, float(signal.minimum))
    if signal.maximum is not None:
        hi = min(hi, float(signal.maximum))
    return lo, hi


class CanFrameCodec:
    """Encode and decode the messages of one DBC, filling and checking counter and CRC.

    Not thread-safe across calls of the same kind, but encode and decode keep separate state (the
    transmit counters and the last received counters), so one thread may encode while another decodes.

    Attributes:
        db: the CAN database.
        rejected: how many frames :meth:`decode` rejected, by reason (keys in ``REJECT_REASONS``).
    """

    def __init__(
        self, db: cantools.database.can.Database, *, counter_signal: str = "counter", crc_signal: str = "crc"
    ) -> None:
        """Wrap ``db``; ``counter_signal`` / ``crc_signal`` name the protection signals in it.

        Raises:
            ValueError: if a message's crc signal is not an 8-bit signal in byte 7 of an 8-byte
                message (the ICD's layout; the CRC over bytes 0-6 would otherwise cover itself).
        """
        self.db = db
        self.counter_signal = counter_signal
        self.crc_signal = crc_signal
        self.rejected: Counter[str] = Counter()
        # Standard and extended ids are different frames on the wire: key on both.
        self._by_id: dict[tuple[int, bool], DbcMessage] = {}
        self._limits: dict[str, dict[str, tuple[float, float]]] = {}
        self._tx_counter: dict[str, int] = {}
        self._rx_counter: dict[str, int] = {}
        for message in db.messages:
            self._by_id[(message.frame_id, bool(message.is_extended_frame))] = message
            self._limits[message.name] = {s.name: _physical_limits(s) for s in message.signals}
            names = {s.name for s in message.signals}
            if crc_signal in names:
                crc = message.get_signal_by_name(crc_signal)
                if not (
                    message.length == CRC_COVERED_BYTES + 1
                    and crc.length == 8
                    and crc.byte_order == "little_endian"
                    and crc.start == 8 * CRC_COVERED_BYTES
                ):
                    raise ValueError(
                        f"message {message.name}: signal {crc_signal!r} must be 8 bits in byte 7 of an "
                        f"8-byte message (CRC-8 over bytes 0-6)"
                    )

    @classmethod
    def from_file(
        cls, path: str | Path, *, counter_signal: str = "counter", crc_signal: str = "crc"
    ) -> CanFrameCodec:
        """Load the DBC at ``path``.

        Raises:
            BackendError: naming the file if it is missing, unreadable, does not parse or violates
                the ICD layout checked by ``__init__``.
        """
        try:
            db = cantools.database.load_file(str(path))
        except FileNotFoundError:
            raise BackendError(f"{path}: CAN database not found") from None
        except Exception as exc:  # cantools raises many parser error types; all mean "unusable file"
            raise BackendError(f"{path}: cannot load CAN database: {type(exc).__name__}: {exc}") from exc
        if not isinstance(db, cantools.database.can.Database):
            raise BackendError(f"{path}: not a CAN database (got {type(db).__name__})")
        try:
            return cls(db, counter_signal=counter_signal, crc_signal=crc_signal)
        except ValueError as exc:
            raise BackendError(f"{path}: {exc}") from exc

    def message(self, name: str) -> DbcMessage:
        """The DBC message called ``name``.

        Raises:
            ValueError: if there is none.
        """
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            known = ", ".join(m.name for m in self.db.messages)
            raise ValueError(f"no message {name!r} in the CAN database (have: {known})") from None

    def signal_limits(self, message: str, signal: str) -> tuple[float, float]:
        """[lo, hi] physical values of ``message.signal`` are clamped into by :meth:`encode`.

        Raises:
            ValueError: for an unknown message or signal.
        """
        limits = self._limits[self.message(message).name]
        if signal not in limits:
            raise ValueError(f"message {message}: no signal {signal!r} (have: {', '.join(limits)})")
        return limits[signal]

    def encode(self, message: str, signals: Mapping[str, float]) -> can.Message:
        """A frame of ``message`` carrying the physical ``signals`` (DBC units).

        Signals not given are 0; values are clamped into the DBC signal's [min, max] (and into what
        its bits can hold), so an out-of-range number never raises. The counter signal, if the
        message has one, is filled from this codec's rolling counter for the message (+1 mod 16 per
        call) and the crc signal with CRC-8/SAE-J1850 of bytes 0-6; values given for either are
        overwritten.

        Raises:
            ValueError: for an unknown message or signal name, or a NaN / infinite value.
        """
        msg = self.message(message)
        limits = self._limits[msg.name]
        for name in signals:
            if name not in limits:
                raise ValueError(f"message {message}: no signal {name!r} (have: {', '.join(limits)})")
        values: dict[str, float] = {}
        for name, (lo, hi) in limits.items():
            value = float(signals.get(name, 0.0))
            if not math.isfinite(value):
                raise ValueError(f"message {message}: signal {name!r} is {value}, not a finite number")
            values[name] = min(max(value, lo), hi)
        if self.counter_signal in limits:
            counter = msg.get_signal_by_name(self.counter_signal)
            n = self._tx_counter.get(message, 0)
            values[self.counter_signal] = n
            self._tx_counter[message] = (n + 1) % (1 << counter.length)
        has_crc = self.crc_signal in limits
        if has_crc:
            values[self.crc_signal] = 0
        data = bytearray(msg.encode(values, scaling=True, strict=False))
        if has_crc:
            # The crc byte is outside bytes 0-6 (checked in __init__), so it is set after packing.
            data[CRC_COVERED_BYTES] = crc8_sae_j1850(data[:CRC_COVERED_BYTES])
        return can.Message(
            arbitration_id=msg.frame_id,
            is_extended_id=bool(msg.is_extended_frame),
            data=bytes(data),
            dlc=len(data),
        )

    def decode(self, msg: can.Message) -> DecodedFrame | None:
        """The accepted content of ``msg``, or None (reason counted in :attr:`rejected`).

        Rejections: ``unknown_id`` (not in the DBC), ``malformed`` (remote or error frame, or
        cantools cannot unpack it), ``length`` (dlc or data length differs from the DBC length),
        ``crc`` (crc signal is not CRC-8/SAE-J1850 of bytes 0-6), ``counter`` (the counter repeats
        the previous accepted frame of the same id). Never raises.
        """
        try:
            return self._decode(msg)
        except Exception:  # a decoder that raises would take the receiver thread down with it
            self.rejected["malformed"] += 1
            return None

    def _decode(self, msg: can.Message) -> DecodedFrame | None:
        if msg.is_error_frame or msg.is_remote_frame:
            self.rejected["malformed"] += 1
            return None
        dbc = self._by_id.get((int(msg.arbitration_id), bool(msg.is_extended_id)))
        if dbc is None:
            self.rejected["unknown_id"] += 1
            return None
        data = bytes(msg.data)
        if len(data) != dbc.length or msg.dlc != dbc.length:
            self.rejected["length"] += 1
            return None
        try:
            # Without decode_containers and decode_choices, decode() returns one number per signal;
            # cantools types it for containers and choice strings too.
            raw = cast(dict[str, int | float], dbc.decode(data, decode_choices=False, scaling=False))
            physical = cast(dict[str, int | float], dbc.decode(data, decode_choices=False, scaling=True))
        except Exception:  # cantools' DecodeError and friends: the bytes do not fit the message
            self.rejected["malformed"] += 1
            return None
        if self.crc_signal in raw and int(raw[self.crc_signal]) != crc8_sae_j1850(data[:CRC_COVERED_BYTES]):
            self.rejected["crc"] += 1
            return None
        if self.counter_signal in raw:
            counter = int(raw[self.counter_signal])
            if self._rx_counter.get(dbc.name) == counter:
                self.rejected["counter"] += 1
                return None
            self._rx_counter[dbc.name] = counter
        return DecodedFrame(
            name=dbc.name,
            frame_id=dbc.frame_id,
            signals={k: float(v) for k, v in physical.items()},
            raw={k: int(v) for k, v in raw.items()},
        )

    def reset_counters(self) -> None:
        """Forget the last received counters (after a reconnect the rig's counter may be anywhere)."""
        self._rx_counter.clear()


__all__ = ["CRC_COVERED_BYTES", "REJECT_REASONS", "CanFrameCodec", "DecodedFrame"]
