"""Helpers shared by the tests (importable as ``support``: pytest puts ``tests/`` on the path)."""

from __future__ import annotations

import os
import selectors
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from typing import IO


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.01) -> None:
    """Poll ``predicate`` until it is true; fail naming ``what`` after ``timeout_s`` (a bounded
    wait on a condition, never a fixed delay).

    Raises:
        AssertionError: the condition did not hold in time.
    """
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class Output:
    """A child's pipe, read without blocking past a deadline; keeps everything it read.

    (tests/deploy/test_units.py keeps a copy of its own: it also runs as a script inside the units'
    sandboxes, where this module is not importable.)"""

    def __init__(self, stream: IO[bytes] | None) -> None:
        assert stream is not None
        self.stream = stream
        self.text = ""
        os.set_blocking(stream.fileno(), False)

    def wait_for(self, want: str, timeout_s: float) -> str:
        """The first complete line containing ``want`` within ``timeout_s`` ('' if none came)."""
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.stream, selectors.EVENT_READ)
            while True:
                for line in self.text.splitlines(keepends=True):
                    if want in line and line.endswith("\n"):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    return ""
                chunk = os.read(self.stream.fileno(), 65536)
                if not chunk:
                    return ""
                self.text += chunk.decode(errors="replace")

    def rest(self) -> str:
        """Everything, once the child has exited."""
        os.set_blocking(self.stream.fileno(), True)
        self.text += self.stream.read().decode(errors="replace")
        return self.text


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
    """SIGTERM a child and wait ``timeout_s`` for it to exit; kill it if it does not."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
