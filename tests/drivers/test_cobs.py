"""COBS: the reference vectors of Cheshire & Baker's scheme (as tabulated on Wikipedia) and properties."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.cobs import CobsError, cobs_decode, cobs_encode

# (data, encoding without the 0x00 delimiter)
VECTORS = [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    # 254 non-zero bytes: one full block and no empty block after it
    (bytes(range(0x01, 0xFF)), b"\xff" + bytes(range(0x01, 0xFF))),
    (bytes(range(0x00, 0xFF)), b"\x01\xff" + bytes(range(0x01, 0xFF))),
    (bytes(range(0x01, 0x100)), b"\xff" + bytes(range(0x01, 0xFF)) + b"\x02\xff"),
    (bytes(range(0x02, 0x100)) + b"\x00", b"\xff" + bytes(range(0x02, 0x100)) + b"\x01\x01"),
    (bytes(range(0x03, 0x100)) + b"\x00\x01", b"\xfe" + bytes(range(0x03, 0x100)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("data", "encoded"), VECTORS, ids=[f"len{len(d)}-{d[:4].hex()}" for d, _ in VECTORS])
def test_reference_vectors(data: bytes, encoded: bytes) -> None:
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


@pytest.mark.parametrize(
    "bad",
    [
        b"",  # not even a code byte
        b"\x03\x11",  # block claims 2 data bytes, has 1
        b"\x05\x11\x22\x33",
        b"\x02\x11\x00",  # a zero inside the frame
        b"\x00",
        b"\xff" + bytes(range(1, 100)),  # a full block cut short
    ],
)
def test_malformed_raises_cobs_error(bad: bytes) -> None:
    with pytest.raises(CobsError):
        cobs_decode(bad)
    assert issubclass(CobsError, ValueError)


@given(st.binary(max_size=1200))
def test_round_trip_and_no_zero_bytes(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    # the paper's bound: one byte per 254 of data, plus one
    assert len(data) + 1 <= len(encoded) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(encoded) == data


@given(st.binary(max_size=300))
def test_decode_raises_only_cobs_error(data: bytes) -> None:
    with contextlib.suppress(CobsError):  # anything else escaping fails the test
        cobs_decode(data)
