"""Consistent Overhead Byte Stuffing (Cheshire & Baker, IEEE/ACM Trans. Networking 7(2), 1999).

COBS rewrites a byte string so that it contains no 0x00, at a cost of at most one byte per 254 (plus
one), so that 0x00 can delimit frames on a byte stream: a receiver that loses sync simply waits for
the next 0x00 (the gripper ICD, docs/icd.md).

The encoded form is a sequence of blocks ``code, data[code - 1]``: each block stands for its
``code - 1`` data bytes followed by an implied 0x00, except that a block with code 0xFF (254 data
bytes, the longest) implies no zero, and the implied zero of the last block is dropped. The
delimiter itself is not part of what :func:`cobs_encode` returns.
"""

from __future__ import annotations


class CobsError(ValueError):
    """A byte string is not a valid COBS encoding."""


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data``.

    Returns:
        The encoding: ``len(data) + 1 + len(data) // 254`` bytes at most, none of them 0x00, without
        the frame delimiter. ``b""`` encodes as ``b"\\x01"``.
    """
    out = bytearray()
    src = bytes(data)
    code_at = 0  # index in ``out`` of the code byte of the block being filled
    out.append(0)
    code = 1
    n = len(src)
    for i, byte in enumerate(src):
        if byte:
            out.append(byte)
            code += 1
        if not byte or code == 0xFF:
            out[code_at] = code
            code = 1
            # A full block that ends the input needs no empty block after it (the paper's and
            # Wikipedia's reference encoder): 254 non-zero bytes encode in 255 bytes, not 256.
            if not byte or i + 1 < n:
                code_at = len(out)
                out.append(0)
            else:
                code_at = -1
    if code_at >= 0:
        out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS-encoded frame (without its 0x00 delimiter).

    Raises:
        CobsError: if ``data`` is empty, contains 0x00, or a block's code points past the end.
    """
    src = bytes(data)
    n = len(src)
    if n == 0:
        raise CobsError("empty COBS frame (even empty data encodes as one byte)")
    if 0 in src:
        raise CobsError(f"0x00 inside a COBS frame at offset {src.index(0)}")
    out = bytearray()
    i = 0
    while i < n:
        code = src[i]
        end = i + code
        if end > n:
            raise CobsError(f"COBS block at offset {i} needs {code - 1} data bytes, only {n - i - 1} left")
        out += src[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


__all__ = ["CobsError", "cobs_decode", "cobs_encode"]
