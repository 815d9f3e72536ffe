"""systemd's notify protocol (sd_notify(3)) without a library: a datagram to ``$NOTIFY_SOCKET``.

``NOTIFY_SOCKET`` is a filesystem path or, starting with ``@``, a Linux abstract socket name. The
daemon sends ``READY=1`` after its first good sensor read, ``STATUS=...`` lines, ``WATCHDOG=1`` from
the control loop itself at half of ``WATCHDOG_USEC`` (so a stalled loop stops feeding systemd's
watchdog and gets restarted) and ``STOPPING=1`` when it begins to stop. Outside systemd (no
``NOTIFY_SOCKET``) every call is a no-op. A failed send is counted, never raised: telling systemd is
never worth stopping the rig for.
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Mapping


class SystemdNotifier:
    """Sends sd_notify messages; see the module docstring.

    Args:
        environ: where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` (tests pass a dict).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + path[1:] if path.startswith("@") else path
        self.failures = 0
        self.sent = 0
        self.watchdog_interval_s = math.inf
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 2e6  # half the timeout, as sd_watchdog_enabled(3) advises
        self._sock: socket.socket | None = None
        if self.address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            except OSError:
                self.failures += 1

    @property
    def enabled(self) -> bool:
        """True when running under a service manager that listens."""
        return self._sock is not None

    @property
    def watchdog_enabled(self) -> bool:
        return self.enabled and math.isfinite(self.watchdog_interval_s)

    def notify(self, *lines: str) -> bool:
        """Send ``lines`` (``"READY=1"``, ``"STATUS=..."``) as one datagram. Returns True if sent."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
        except OSError:
            self.failures += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *((f"STATUS={status}",) if status else ()))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *((f"STATUS={status}",) if status else ()))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
