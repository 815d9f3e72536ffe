"""The gripper serial ICD: frames against hand-computed bytes, and the resynchronising decoder."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.cobs import cobs_encode
from drivers.crc import crc16_ccitt_false
from drivers.serial.protocol import (
    MAX_FRAME_BYTES,
    CommandFrame,
    Frame,
    FrameDecoder,
    HeartbeatFrame,
    SensorsFrame,
    encode_frame,
    encode_payload,
)


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit (poly 0x1021, init 0xFFFF, not reflected, xorout 0): an
    implementation independent of the table-driven one under test."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def wire(payload: bytes, crc: int | None = None) -> bytes:
    """A frame on the wire built by hand from a payload (optionally with a chosen CRC)."""
    crc = crc16_bitwise(payload) if crc is None else crc
    return cobs_encode(payload + struct.pack("<H", crc)) + b"\x00"


def test_bitwise_crc_is_the_icd_crc() -> None:
    assert crc16_bitwise(b"123456789") == 0x29B1  # the catalogue check value
    assert crc16_ccitt_false(b"123456789") == 0x29B1


# -- encoding against hand-computed bytes --------------------------------------------------------


def test_sensors_frame_bytes() -> None:
    frame = SensorsFrame(seq=7, slip_mm_s=12.34, force_mN=256.0, gap_mm=61.5, contact=True, sensor_fault=True)
    # type 01, seq 07, slip 1234 = 0x04d2, force 256 = 0x0100, gap 6150 = 0x1806, status 0b11
    payload = bytes.fromhex("01 07 d2 04 00 01 06 18 03")
    assert crc16_bitwise(payload) == 0x6DC8
    decoded = payload + b"\xc8\x6d"  # CRC little endian
    assert len(decoded) == 11
    # COBS by hand: [01 07 d2 04] zero [01 06 18 03 c8 6d] -> 05 01 07 d2 04 | 07 01 06 18 03 c8 6d
    expected = bytes.fromhex("05 01 07 d2 04 07 01 06 18 03 c8 6d 00")
    assert encode_payload(frame) == payload
    assert encode_frame(frame) == expected
    assert FrameDecoder().feed(expected) == [frame]


def test_command_frame_bytes() -> None:
    frame = CommandFrame(seq=42, motor_voltage_V=-1.234, enable=True)
    payload = bytes.fromhex("02 2a 2e fb 01")  # -1234 mV = 0xfb2e
    assert crc16_bitwise(payload) == 0x48B7
    expected = bytes.fromhex("08 02 2a 2e fb 01 b7 48 00")  # no zero: one block of 7
    assert encode_frame(frame) == expected
    assert FrameDecoder().feed(expected) == [frame]


def test_heartbeat_frame_bytes() -> None:
    frame = HeartbeatFrame(seq=5, state=2, fault_code=0, uptime_ms=123_456)
    payload = bytes.fromhex("03 05 02 00 40 e2 01 00")  # 123456 = 0x0001e240
    assert crc16_bitwise(payload) == 0x9850
    expected = bytes.fromhex("04 03 05 02 04 40 e2 01 03 50 98 00")
    assert encode_frame(frame) == expected
    assert FrameDecoder().feed(expected) == [frame]


def test_encode_rounds_and_clamps() -> None:
    big = SensorsFrame(258, 1e6, math.inf, -3.0, False, False)
    assert encode_payload(big) == bytes.fromhex("01 02 ff ff ff ff 00 00 00")  # seq mod 256
    assert encode_payload(SensorsFrame(0, 0.004, 0.6, 0.016, False, True))[2:] == bytes.fromhex(
        "00 00 01 00 02 00 02"
    )
    assert encode_payload(CommandFrame(0, 40.0, False)) == bytes.fromhex("02 00 ff 7f 00")
    assert encode_payload(CommandFrame(0, -math.inf, True)) == bytes.fromhex("02 00 00 80 01")
    assert encode_payload(CommandFrame(0, 0.0004, True))[2:4] == b"\x00\x00"
    assert encode_payload(HeartbeatFrame(1, 300, -1, 2**40)) == bytes.fromhex("03 01 ff 00 ff ff ff ff")


@pytest.mark.parametrize(
    "frame",
    [
        SensorsFrame(0, math.nan, 0.0, 0.0, False, False),
        SensorsFrame(0, 0.0, 0.0, math.nan, False, False),
        CommandFrame(0, math.nan, True),
        HeartbeatFrame(0, math.nan, 0, 0),  # type: ignore[arg-type]
    ],
)
def test_encode_nan_raises(frame: Frame) -> None:
    with pytest.raises(ValueError, match="NaN"):
        encode_frame(frame)


def test_encode_rejects_other_objects() -> None:
    with pytest.raises(TypeError):
        encode_frame((1, 2, 3))  # type: ignore[arg-type]


# -- the decoder -----------------------------------------------------------------------------------

S1 = SensorsFrame(1, 1.0, 100.0, 50.0, True, False)
S2 = SensorsFrame(2, 2.0, 200.0, 49.0, True, False)
S3 = SensorsFrame(3, 3.0, 300.0, 48.0, False, False)
H1 = HeartbeatFrame(1, 2, 0, 1000)


def test_byte_by_byte_and_many_per_chunk() -> None:
    stream = encode_frame(S1) + encode_frame(H1) + encode_frame(S2)
    dec = FrameDecoder()
    out: list[Frame] = []
    for i in range(len(stream)):
        out += dec.feed(stream[i : i + 1])
    assert out == [S1, H1, S2]
    assert FrameDecoder().feed(stream) == [S1, H1, S2]
    assert not dec.rejected


def test_resync_after_garbage() -> None:
    dec = FrameDecoder()
    # a frame cut short runs into the next one: both are lost as one bad chunk, the third decodes
    out = dec.feed(encode_frame(S1)[:5] + encode_frame(S2) + encode_frame(S3))
    assert out == [S3]
    assert sum(dec.rejected.values()) == 1
    # line noise with zeros in it, then frames again
    dec = FrameDecoder()
    out = dec.feed(b"\x13\x37\xfe\x00\x05\x01\x02\x00\x02\x00\x01\x00" + encode_frame(S1))
    assert out == [S1]
    assert dec.rejected["cobs"] == 3  # 13 37 fe, 05 01 02 and 02: blocks running past the end
    assert dec.rejected["length"] == 1  # 01: decodes to nothing
    # empty chunks (leading or doubled delimiters) are skipped, not counted
    dec = FrameDecoder()
    assert dec.feed(b"\x00\x00" + encode_frame(S1) + b"\x00\x00\x00" + encode_frame(S2)) == [S1, S2]
    assert not dec.rejected


def test_rejects_bad_crc() -> None:
    dec = FrameDecoder()
    payload = encode_payload(S1)
    good = crc16_bitwise(payload)
    assert dec.feed(wire(payload, good ^ 0x0001)) == []
    assert dec.feed(wire(payload[:-1] + b"\x03", good)) == []  # a flipped status bit
    assert dec.rejected == {"crc": 2}
    assert dec.feed(wire(payload)) == [S1]


def test_rejects_bad_length_and_unknown_type() -> None:
    dec = FrameDecoder()
    assert dec.feed(wire(encode_payload(S1) + b"\x00")) == []  # one byte too many, valid CRC
    assert dec.feed(wire(encode_payload(CommandFrame(1, 1.0, True))[:-1])) == []  # one too few
    assert dec.feed(cobs_encode(b"\x01\x02\x03") + b"\x00") == []  # shorter than type+seq+CRC
    assert dec.rejected["length"] == 3
    assert dec.feed(wire(b"\x7f\x01" + bytes(7))) == []
    assert dec.feed(wire(b"\x00\x01\x02\x03")) == []
    assert dec.rejected["type"] == 2
    assert sum(dec.rejected.values()) == 5


def test_rejects_repeated_seq_per_type() -> None:
    dec = FrameDecoder()
    assert dec.feed(encode_frame(S1)) == [S1]
    assert dec.feed(encode_frame(S1._replace(force_mN=101.0))) == []  # same seq as the last SENSORS
    assert dec.rejected == {"seq": 1}
    assert dec.feed(encode_frame(H1)) == [H1]  # seq 1 too, but another type
    assert dec.feed(encode_frame(S2)) == [S2]
    assert dec.feed(encode_frame(S1)) == [S1]  # seq 1 again is fine after seq 2
    assert dec.rejected == {"seq": 1}
    # a rejected frame does not become "the previous accepted" one
    assert dec.feed(encode_frame(S1)) == []
    assert dec.feed(encode_frame(S2)) == [S2]


def test_overflow_is_capped_and_counted_once() -> None:
    dec = FrameDecoder()
    for _ in range(100):  # 100 kB without a delimiter
        assert dec.feed(b"\x55" * 1000) == []
        assert dec.pending_bytes <= MAX_FRAME_BYTES
    assert dec.rejected == {"overflow": 1}
    assert dec.feed(b"\x55\x00" + encode_frame(S1)) == [S1]  # back in sync at the next 0x00
    assert dec.rejected == {"overflow": 1}
    small = FrameDecoder(max_frame_bytes=8)
    assert small.feed(encode_frame(S1)) == []  # 12 encoded bytes do not fit in 8
    assert small.rejected == {"overflow": 1}


def test_reset_forgets_seq_and_forgives_a_cut_first_chunk() -> None:
    dec = FrameDecoder()
    assert dec.feed(encode_frame(S1)) == [S1]
    dec.feed(encode_frame(S2)[:4])  # a partial frame when the port goes away
    dec.reset()
    # the new stream starts mid-frame: its first chunk is dropped without counting ...
    assert dec.feed(encode_frame(S3)[6:] + encode_frame(S2)) == [S2]
    assert not dec.rejected
    # ... and the rig restarted its seq: S2's seq 2 was accepted once more; later garbage counts again
    assert dec.feed(b"\x01\x01\x00") == []
    assert dec.rejected == {"length": 1}
    dec.reset()
    assert dec.feed(encode_frame(S2)) == [S2]  # a valid first chunk is still taken


# -- properties ---------------------------------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)

sensors_frames = st.builds(
    lambda seq, slip, force, gap, c, f: SensorsFrame(seq, slip / 100.0, float(force), gap / 100.0, c, f),
    u8,
    u16,
    u16,
    u16,
    st.booleans(),
    st.booleans(),
)
command_frames = st.builds(
    lambda seq, mv, en: CommandFrame(seq, mv / 1000.0, en), u8, st.integers(-0x8000, 0x7FFF), st.booleans()
)
heartbeat_frames = st.builds(HeartbeatFrame, u8, u8, u8, st.integers(0, 0xFFFFFFFF))
frames = st.one_of(sensors_frames, command_frames, heartbeat_frames)


@given(frames)
def test_round_trip_all_field_values(frame: Frame) -> None:
    dec = FrameDecoder()
    assert dec.feed(encode_frame(frame)) == [frame]
    assert not dec.rejected


@given(st.lists(st.binary(max_size=64), max_size=30), st.integers(1, 300))
def test_feed_never_raises(chunks: list[bytes], cap: int) -> None:
    dec = FrameDecoder(max_frame_bytes=cap)
    for chunk in chunks:
        out = dec.feed(chunk)
        assert all(isinstance(f, SensorsFrame | CommandFrame | HeartbeatFrame) for f in out)
        assert dec.pending_bytes <= cap
    assert all(n > 0 for n in dec.rejected.values())


@given(
    st.lists(frames, min_size=1, max_size=8),
    st.binary(max_size=40),
    st.lists(st.integers(0, 200), max_size=10),
)
def test_resync_and_any_chunking(sent: list[Frame], garbage: bytes, cuts: list[int]) -> None:
    # Frames of one type need distinct consecutive seqs to be accepted: renumber them.
    last: dict[type, int] = {}
    renumbered = []
    for f in sent:
        seq = (last.get(type(f), -1) + 1) & 0xFF
        last[type(f)] = seq
        renumbered.append(f._replace(seq=seq))
    stream = garbage + b"\x00" + b"".join(encode_frame(f) for f in renumbered)
    dec = FrameDecoder()
    out: list[Frame] = []
    start = 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts):
        out += dec.feed(stream[start:cut])
        start = max(start, cut)
    out += dec.feed(stream[start:])
    # Whatever the garbage decoded to (a valid frame there would need a CRC collision), the frames
    # after the delimiter all come out, in order, at the end.
    assert out[len(out) - len(renumbered) :] == renumbered
