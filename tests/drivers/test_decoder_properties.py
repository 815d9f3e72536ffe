"""No byte sequence makes a frame decoder raise: property tests of every decoder between a wire and hil.

* ``drivers.serial.protocol.FrameDecoder``: arbitrary chunks (line noise, COBS-shaped noise, runs
  of 0x00, frames longer than the cap, valid frames mixed in) only ever give frames as values and
  counted rejections; the result does not depend on how the stream is cut.
* ``drivers.cobs.cobs_decode``: raises its documented :class:`~drivers.cobs.CobsError` (a
  ``ValueError``) exactly when the input is empty, holds 0x00 or a block overruns, nothing else.
* ``drivers.can.codec.CanFrameCodec.decode`` (the CAN backend's path into cantools): any arbitration
  id, data and dlc, including CRC-valid data that reaches cantools and the counter check.
* the slcan line parser of the emulator's USB-CAN adapter (``SlcanPtyDevice``), on a real pty.

Plus round trips where they are cheap. Deterministic: ``derandomize=True``.
"""

from __future__ import annotations

import os
import select
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can.codec import REJECT_REASONS, CanFrameCodec, DecodedFrame
from drivers.cobs import CobsError, cobs_decode, cobs_encode
from drivers.crc import crc8_sae_j1850, crc16_ccitt_false
from drivers.serial.protocol import (
    MAX_FRAME_BYTES,
    CommandFrame,
    FrameDecoder,
    HeartbeatFrame,
    SensorsFrame,
    encode_frame,
)
from sim_backends.emulator.slcan_device import SlcanPtyDevice

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "deploy" / "beam.dbc"
SERIAL_REASONS = {"cobs", "crc", "length", "type", "seq", "overflow"}

SETTINGS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=300,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

# ---------------------------------------------------------------------- serial frames

u8 = st.integers(0, 255)
frames = st.one_of(
    st.builds(
        SensorsFrame,
        u8,
        st.floats(0, 655.35),
        st.floats(0, 65535),
        st.floats(0, 655.35),
        st.booleans(),
        st.booleans(),
    ),
    st.builds(CommandFrame, u8, st.floats(-32.768, 32.767), st.booleans()),
    st.builds(HeartbeatFrame, u8, u8, u8, st.integers(0, 0xFFFFFFFF)),
)
cobs_noise = st.binary(max_size=40).map(lambda b: cobs_encode(b) + b"\x00")
"""COBS-valid chunks whose content is noise: they pass the COBS layer and fail CRC, type or length."""
crc_valid_noise = st.binary(min_size=0, max_size=16).map(
    lambda p: cobs_encode(p + crc16_ccitt_false(p).to_bytes(2, "little")) + b"\x00"
)
"""Payloads with a correct CRC but any type and length: they reach the type, length and seq checks."""
chunk = st.one_of(
    st.binary(max_size=64),
    st.binary(min_size=1, max_size=8).map(lambda b: b * 50),  # long runs, often without a 0x00
    st.integers(1, 3000).map(lambda n: b"\xff" * n),  # longer than any cap: overflow
    st.integers(1, 8).map(lambda n: b"\x00" * n),  # empty frames, runs of delimiters
    cobs_noise,
    crc_valid_noise,
    frames.map(encode_frame),
    frames.map(lambda f: encode_frame(f)[:-1]),  # a frame without its delimiter
)
caps = st.one_of(st.just(MAX_FRAME_BYTES), st.integers(0, 40))


def _feed_all(decoder: FrameDecoder, chunks: list[bytes]) -> list[object]:
    out: list[object] = []
    for c in chunks:
        got = decoder.feed(c)
        assert isinstance(got, list)
        out.extend(got)
        assert decoder.pending_bytes <= decoder.max_frame_bytes
    return out


@SETTINGS
@given(chunks=st.lists(chunk, max_size=30), cap=caps, reset_at=st.integers(-1, 30))
def test_frame_decoder_never_raises_and_counts_every_drop(
    chunks: list[bytes], cap: int, reset_at: int
) -> None:
    decoder = FrameDecoder(max_frame_bytes=cap)
    out: list[object] = []
    for i, c in enumerate(chunks):
        if i == reset_at:
            decoder.reset()  # a reopened port: the lenient first chunk must not raise either
        out.extend(_feed_all(decoder, [c]))
    assert all(isinstance(f, SensorsFrame | CommandFrame | HeartbeatFrame) for f in out)
    assert decoder.accepted == len(out)
    assert set(decoder.rejected) <= SERIAL_REASONS
    assert all(n > 0 for n in decoder.rejected.values())
    if reset_at < 0:
        # Without a reset nothing is forgiven: every non-empty delimited chunk is either a frame or a
        # counted rejection (overflowed chunks are counted once, as "overflow").
        stream = b"".join(chunks)
        delimited = stream.split(b"\x00")[:-1]
        non_empty = [d for d in delimited if d]
        fitting = [d for d in non_empty if len(d) <= cap]
        assert decoder.accepted + sum(decoder.rejected.values()) - decoder.rejected["overflow"] == len(
            fitting
        )
        assert decoder.rejected["overflow"] == len(non_empty) - len(fitting) + (
            len(stream.rsplit(b"\x00", 1)[-1]) > cap
        )


@SETTINGS
@given(chunks=st.lists(chunk, max_size=20), cuts=st.lists(st.integers(0, 4000), max_size=10), cap=caps)
def test_frame_decoder_result_does_not_depend_on_the_chunking(
    chunks: list[bytes], cuts: list[int], cap: int
) -> None:
    stream = b"".join(chunks)
    whole = FrameDecoder(max_frame_bytes=cap)
    expected = _feed_all(whole, [stream])
    points = sorted({min(c, len(stream)) for c in cuts})
    pieces = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    cut = FrameDecoder(max_frame_bytes=cap)
    assert _feed_all(cut, pieces) == expected
    assert cut.rejected == whole.rejected
    assert cut.accepted == whole.accepted
    assert cut.pending_bytes == whole.pending_bytes


@SETTINGS
@given(garbage=st.lists(chunk, max_size=10), frame=frames)
def test_frame_decoder_resynchronises_at_the_next_delimiter(garbage: list[bytes], frame: object) -> None:
    decoder = FrameDecoder()
    # The 0x00 ends whatever the garbage left half-made (which may itself complete a frame).
    before = _feed_all(decoder, [*garbage, b"\x00"])
    after = decoder.feed(encode_frame(frame))  # type: ignore[arg-type]
    last_same_type = [f for f in before if type(f) is type(frame)]
    wire = encode_frame(frame)[:-1]  # type: ignore[arg-type]
    if last_same_type and last_same_type[-1].seq == frame.seq:  # type: ignore[attr-defined]
        assert after == [] and decoder.rejected["seq"] >= 1  # a repeated seq is refused, not raised
    else:
        # The frame after the garbage arrives exactly (values at the wire's resolution).
        assert after == [FrameDecoder().feed(wire + b"\x00")[0]]


@SETTINGS
@given(frame=frames)
def test_serial_frames_round_trip_at_the_wire_resolution(frame: object) -> None:
    (decoded,) = FrameDecoder().feed(encode_frame(frame))  # type: ignore[arg-type]
    assert type(decoded) is type(frame)
    assert encode_frame(decoded) == encode_frame(frame)  # type: ignore[arg-type]
    if isinstance(frame, SensorsFrame):
        assert abs(decoded.slip_mm_s - frame.slip_mm_s) <= 0.005 + 1e-9
        assert abs(decoded.force_mN - frame.force_mN) <= 0.5 + 1e-9
    if isinstance(frame, CommandFrame):
        assert abs(decoded.motor_voltage_V - frame.motor_voltage_V) <= 0.0005 + 1e-9
        assert decoded.enable == frame.enable


# ---------------------------------------------------------------------- COBS


def _cobs_valid(data: bytes) -> bool:
    """The decoder's documented contract, from the definition: non-empty, no 0x00, no overrun."""
    if not data or 0 in data:
        return False
    i = 0
    while i < len(data):
        i += data[i]
    return i == len(data)


cobs_inputs = st.one_of(
    st.binary(max_size=600),
    st.binary(max_size=600).map(cobs_encode),
    st.binary(min_size=1, max_size=600).map(lambda b: cobs_encode(b)[:-1]),  # cut short: often an overrun
    st.lists(st.integers(1, 255), max_size=300).map(bytes),  # no zeros at all
)


@SETTINGS
@given(data=cobs_inputs)
def test_cobs_decode_raises_only_its_documented_error_exactly_when_documented(data: bytes) -> None:
    try:
        decoded = cobs_decode(data)
    except CobsError:
        assert not _cobs_valid(data)
        return
    assert _cobs_valid(data)
    assert isinstance(decoded, bytes)
    # Not every valid encoding is canonical, but the decoded bytes always re-encode to something
    # that decodes to them again.
    assert cobs_decode(cobs_encode(decoded)) == decoded
    assert issubclass(CobsError, ValueError)


@SETTINGS
@given(data=st.binary(max_size=2000))
def test_cobs_round_trip(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(encoded) == data


# ---------------------------------------------------------------------- CAN codec

KNOWN_IDS = [0x110, 0x210, 0x710]


def _with_crc(data: bytes) -> bytes:
    return data[:7] + bytes([crc8_sae_j1850(data[:7])])


can_data = st.one_of(
    st.binary(max_size=8),
    st.binary(min_size=8, max_size=8).map(_with_crc),  # passes the CRC: reaches cantools and the counter
    st.binary(max_size=64),  # CAN FD lengths where classic CAN is expected
)


@SETTINGS
@given(
    traffic=st.lists(
        st.tuples(
            st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x1FFFFFFF)),
            st.booleans(),
            can_data,
            st.one_of(st.none(), st.integers(0, 15), st.integers(16, 64)),
            st.sampled_from(["data", "data", "remote", "error", "fd"]),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_can_codec_decode_never_raises_and_counts_every_rejection(
    traffic: list[tuple[int, bool, bytes, int | None, str]],
) -> None:
    codec = CanFrameCodec.from_file(DBC)
    accepted = 0
    for frame_id, extended, data, dlc, kind in traffic:
        msg = can.Message(
            arbitration_id=frame_id,
            is_extended_id=extended,
            data=data,
            dlc=len(data) if dlc is None else dlc,
            is_remote_frame=kind == "remote",
            is_error_frame=kind == "error",
            is_fd=kind == "fd",
            check=False,
        )
        before = sum(codec.rejected.values())
        result = codec.decode(msg)
        assert result is None or isinstance(result, DecodedFrame)
        assert sum(codec.rejected.values()) - before == (result is None)
        if result is not None:
            accepted += 1
            assert result.frame_id == frame_id and not extended
            assert all(isinstance(v, float) for v in result.signals.values())
            assert all(isinstance(v, int) for v in result.raw.values())
    assert set(codec.rejected) <= set(REJECT_REASONS)
    assert accepted + sum(codec.rejected.values()) == len(traffic)


def _message_values(codec: CanFrameCodec) -> st.SearchStrategy[tuple[str, dict[str, float]]]:
    """A DBC message and physical values for its signals (anywhere, clamped by encode)."""

    def for_message(name: str) -> st.SearchStrategy[tuple[str, dict[str, float]]]:
        msg = codec.message(name)
        signals = [s.name for s in msg.signals if s.name not in ("counter", "crc")]
        values = st.fixed_dictionaries(
            {s: st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False) for s in signals}
        )
        return values.map(lambda v: (name, v))

    return st.sampled_from([m.name for m in codec.db.messages]).flatmap(for_message)


_CODEC = CanFrameCodec.from_file(DBC)


@SETTINGS
@given(case=st.lists(_message_values(_CODEC), min_size=1, max_size=20))
def test_can_codec_round_trip_within_one_scale_step(case: list[tuple[str, dict[str, float]]]) -> None:
    tx, rx = CanFrameCodec.from_file(DBC), CanFrameCodec.from_file(DBC)
    for name, values in case:
        decoded = rx.decode(tx.encode(name, values))
        assert decoded is not None, rx.rejected  # consecutive counters never repeat, CRC is right
        assert decoded.name == name
        for signal, value in values.items():
            lo, hi = tx.signal_limits(name, signal)
            scale = tx.message(name).get_signal_by_name(signal).scale
            expected = min(max(value, lo), hi)
            assert abs(decoded.signals[signal] - expected) <= scale / 2 + 1e-9 * max(1.0, abs(expected))
    assert sum(rx.rejected.values()) == 0


# ---------------------------------------------------------------------- slcan adapter


@pytest.fixture
def slcan() -> Iterator[SlcanPtyDevice]:
    device = SlcanPtyDevice()
    host = os.open(device.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    device.host_fd = host  # type: ignore[attr-defined]
    yield device
    os.close(host)
    device.close()


def _drain(fd: int) -> bytes:
    out = bytearray()
    while select.select([fd], [], [], 0)[0]:
        try:
            got = os.read(fd, 4096)
        except BlockingIOError:
            break
        if not got:
            break
        out += got
    return bytes(out)


slcan_lines = st.one_of(
    st.binary(max_size=40),
    st.text(alphabet="tTOCSVNFLxX0123456789ABCDEFabcdef_ +-\r\n", max_size=30).map(str.encode),
    st.builds(
        lambda head, ident, dlc, data: f"{head}{ident}{dlc}{data}\r".encode(),
        st.sampled_from("tT"),
        st.text(alphabet="0123456789ABCDEFx_ ", min_size=0, max_size=9),
        st.text(alphabet="0123456789:Z", min_size=0, max_size=1),
        st.text(alphabet="0123456789ABCDEF ", max_size=18),
    ),
)


@SETTINGS
@given(chunks=st.lists(slcan_lines, min_size=1, max_size=12))
def test_slcan_device_never_raises_on_any_host_bytes(slcan: SlcanPtyDevice, chunks: list[bytes]) -> None:
    host: int = slcan.host_fd  # type: ignore[attr-defined]
    bad_before = slcan.bad_lines
    received: list[can.Message] = []
    for c in chunks:
        if c:
            os.write(host, c)
        # The device reads what the pty holds; each call handles every complete line.
        while (msg := slcan.recv(0.0)) is not None:
            received.append(msg)
        _drain(host)  # the adapter's answers: read, so that the pty never fills
    for msg in received:
        assert isinstance(msg, can.Message)
        assert 0 <= len(msg.data) <= 8
    assert slcan.bad_lines >= bad_before


@SETTINGS
@given(
    ident=st.integers(0, 0x7FF) | st.integers(0, 0x1FFFFFFF),
    extended=st.booleans(),
    data=st.binary(max_size=8),
)
def test_slcan_frame_line_round_trips(ident: int, extended: bool, data: bytes) -> None:
    if not extended and ident > 0x7FF:
        ident &= 0x7FF
    head, width = ("T", 8) if extended else ("t", 3)
    line = f"{head}{ident:0{width}X}{len(data)}{data.hex().upper()}"  # what SlcanPtyDevice.send writes
    msg = SlcanPtyDevice._parse_frame(line)
    assert msg is not None
    assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (ident, extended, data)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("t1232AABB", (0x123, False, "aabb")),
        ("T1FFFFFFF0", (0x1FFFFFFF, True, "")),
        ("t7FF80000000000000000", (0x7FF, False, "00" * 8)),
        ("tFFF0", None),  # a standard id above 0x7FF
        ("T200000000", None),  # an extended id above 29 bits
        ("t1_f0", None),  # int("1_f", 16) would take it
        ("t 1f0", None),
        ("t+1f0", None),
        ("t12390", None),  # dlc 9
        ("t1232AAB", None),  # short data
        ("t1232ZZ11", None),
        ("t1\u00b230", None),  # a non-ASCII digit
    ],
)
def test_slcan_frame_lines_are_parsed_strictly(line: str, expected: tuple[int, bool, str] | None) -> None:
    from sim_backends.emulator.slcan_device import SlcanPtyDevice

    msg = SlcanPtyDevice._parse_frame(line)
    if expected is None:
        assert msg is None
    else:
        assert msg is not None
        assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data).hex()) == expected
