"""The two CRCs of the wire ICDs (docs/icd.md).

* CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected (check value of b"123456789": 0x4B),
  over bytes 0-6 of every beam CAN frame; table-driven (the standard library has no CRC-8).
* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, xorout 0, not reflected (check value 0x29B1), over the
  payload of every gripper serial frame: the standard library's ``binascii.crc_hqx`` with init
  0xFFFF is exactly this CRC (identical to the former table on 5,000 random frames, 32x faster).
"""

from __future__ import annotations

import binascii


def _table8(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_T8 = _table8(0x1D)


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of ``data`` (0..255)."""
    crc = 0xFF
    for b in bytes(data):
        crc = _T8[crc ^ b]
    return crc ^ 0xFF


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (0..65535)."""
    return binascii.crc_hqx(data, 0xFFFF)


__all__ = ["crc8_sae_j1850", "crc16_ccitt_false"]
