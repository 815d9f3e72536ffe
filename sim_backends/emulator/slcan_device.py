"""The device side of the slcan (Lawicel ASCII) protocol on a pseudo-terminal.

What a USB-CAN adapter (CANable, USBtin, ...) with the rig behind it looks like to a host: the host
opens the pty's slave with python-can's ``slcan`` interface (``channel = "/dev/pts/N"``), sends
``C``/``S6``/``O`` to set up and open the channel, then frames as ``tIIIL<data hex>\\r``; the adapter
acknowledges commands with ``\\r`` (``\\a`` for an error) and forwards the bus's frames to the host in
the same ``t`` format. Frames are only forwarded while the channel is open, as on an adapter.

The slave end is put in raw mode and kept open here, so the line discipline never echoes or
translates bytes, and the host can close and reopen the port (the emulator lives on).
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import tty
from pathlib import Path

import can

_HEX = re.compile(r"[0-9A-Fa-f]+", re.ASCII)

_OK = b"\r"
_ERROR = b"\a"
MAX_LINE = 64  # the longest slcan line is an extended frame: 1 + 8 + 1 + 16 chars


class SlcanPtyDevice:
    """A pty that speaks slcan like an adapter; a minimal python-can-like ``send``/``recv`` pair.

    Args:
        link: if given, a symlink made to the pty's slave (a stable name, like a udev rule's).

    Attributes:
        path: the slave device (``/dev/pts/N``) the host opens.
        channel_open: True between the host's ``O`` and ``C``.
        dropped: frames not forwarded because the channel was closed or the host does not read.
        bad_lines: lines from the host that were not understood.
    """

    def __init__(self, link: Path | None = None) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link = link
        if link is not None:
            tmp = link.with_name(link.name + ".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.path)
            tmp.replace(link)  # atomic: a host never sees the name half-made
        self.channel_open = False
        self.dropped = 0
        self.bad_lines = 0
        self._buffer = bytearray()
        self._frames: list[can.Message] = []

    # -- to the host -----------------------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        """Forward a bus frame to the host. Returns False when it was dropped."""
        if not self.channel_open:
            self.dropped += 1
            return False
        data = bytes(msg.data)
        if msg.is_extended_id:
            line = f"T{msg.arbitration_id:08X}{len(data)}{data.hex().upper()}"
        else:
            line = f"t{msg.arbitration_id:03X}{len(data)}{data.hex().upper()}"
        return self._write(line.encode() + _OK)

    def _write(self, data: bytes) -> bool:
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            # Nobody reads the slave (the host is away) and the pty buffer is full: a real adapter
            # drops frames it cannot deliver too.
            self.dropped += 1
            return False
        return True

    # -- from the host ---------------------------------------------------------------------------
    def recv(self, timeout: float) -> can.Message | None:
        """The next frame the host sent, waiting up to ``timeout`` s; commands are answered here."""
        if self._frames:
            return self._frames.pop(0)
        ready, _, _ = select.select([self._master], [], [], timeout)
        if not ready:
            return None
        try:
            chunk = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return None
        self._buffer.extend(chunk)
        while True:
            end = self._buffer.find(b"\r")
            if end < 0:
                if len(self._buffer) > MAX_LINE:  # garbage without a terminator: resynchronise
                    self._buffer.clear()
                    self.bad_lines += 1
                break
            line = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            self._handle(line)
        return self._frames.pop(0) if self._frames else None

    def _handle(self, line: bytes) -> None:
        text = line.decode("ascii", errors="replace").strip("\n")
        if not text:
            return
        head = text[0]
        if head in "tT":
            msg = self._parse_frame(text)
            if msg is None:
                self.bad_lines += 1
                self._write(_ERROR)
            elif self.channel_open:
                self._frames.append(msg)
            return
        if head == "O" or head == "L":
            self.channel_open = True
        elif head == "C":
            self.channel_open = False
        elif head in "SsYMmZQ":
            pass  # bit rate, timing, filters, time stamps, auto start: accepted, nothing to do
        elif head == "V":
            self._write(b"V1013" + _OK)
            return
        elif head == "N":
            self._write(b"NHIL0" + _OK)
            return
        elif head == "F":
            self._write(b"F00" + _OK)
            return
        else:
            self.bad_lines += 1
            self._write(_ERROR)
            return
        self._write(_OK)

    @staticmethod
    def _parse_frame(text: str) -> can.Message | None:
        """``tiiildd..`` / ``Tiiiiiiiildd..`` (slcan, Lawicel) as a frame, or None if malformed.

        The id must be exactly 3 (8) hex digits within 0x7FF (0x1FFFFFFF) and the dlc one digit 0-8:
        ``int(x, 16)`` alone would also take ``1_f``, `` 1f`` or ``+1f`` and standard ids up to 0xFFF.
        """
        extended = text[0] == "T"
        id_len = 8 if extended else 3
        id_text = text[1 : 1 + id_len]
        dlc_text = text[1 + id_len : 2 + id_len]
        if len(id_text) != id_len or not _HEX.fullmatch(id_text) or len(dlc_text) != 1:
            return None
        if dlc_text not in "012345678":
            return None
        arbitration_id, dlc = int(id_text, 16), int(dlc_text)
        if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
            return None
        data_text = text[2 + id_len : 2 + id_len + 2 * dlc]
        if len(data_text) != 2 * dlc or not _HEX.fullmatch(data_text or "0"):
            return None
        data = bytes.fromhex(data_text)
        return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data)

    def close(self) -> None:
        """Close both ends and remove the symlink (idempotent)."""
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1
        if self.link is not None and self.link.is_symlink():
            self.link.unlink(missing_ok=True)
