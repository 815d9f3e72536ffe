"""Progress on stderr as a person or a log wants it, and a rate over the last few seconds.

On a terminal a progress line is redrawn in place (a carriage return, twice a second); anywhere else
(a pipe, a file, journald) it comes as plain lines, every few seconds, so that a log holds readable
lines instead of one long line of carriage returns.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import TextIO

TTY_EVERY_S = 0.5
"""Seconds between redraws of a progress line on a terminal."""
PLAIN_EVERY_S = 5.0
"""Seconds between plain progress lines when the stream is not a terminal."""
RATE_WINDOW_S = 5.0
"""The window a :class:`TickRate` averages over, s."""


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is a terminal (False for a closed stream or one without ``isatty``)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class TickRate:
    """Ticks per second over the last ``window_s`` seconds of ``clock``.

    :meth:`mark` the running count now and then (every progress line); :meth:`rate` is the count's
    change over the span from the oldest mark still inside the window (or the last one before it) to
    the newest. A rate averaged since start-up would say thousands of ticks/s on a 20 Hz rig for its
    first line, and would take minutes to show a loop that slowed down.

    Args:
        window_s: the span to average over, s (> 0).
        clock: seconds, monotonic (``time.perf_counter`` by default; tests inject their own).

    Raises:
        ValueError: ``window_s`` is not positive.
    """

    def __init__(
        self, window_s: float = RATE_WINDOW_S, clock: Callable[[], float] = time.perf_counter
    ) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self.clock = clock
        self._marks: deque[tuple[float, int]] = deque()

    def mark(self, count: int) -> None:
        """Note the running ``count`` at the clock's now; marks older than the window are dropped (the
        newest of those stays as the window's start)."""
        now = self.clock()
        marks = self._marks
        marks.append((now, count))
        while len(marks) > 2 and marks[1][0] <= now - self.window_s:
            marks.popleft()

    def rate(self) -> float | None:
        """Counts per second over the window, or None before two marks at different times."""
        if len(self._marks) < 2:
            return None
        (t0, n0), (t1, n1) = self._marks[0], self._marks[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else None


class ProgressLine:
    """A progress line on ``stream``: redrawn in place on a terminal, plain lines elsewhere.

    Call :meth:`due` as often as convenient (it reads the clock once) and :meth:`show` when it says
    so; :meth:`note` prints a line of its own (a warning) without mangling a line being redrawn, and
    :meth:`close` ends the redrawn line.

    Args:
        stream: where the lines go (stderr).
        every_s: seconds between lines; None: :data:`TTY_EVERY_S` on a terminal, else
            :data:`PLAIN_EVERY_S`.
        tty: redraw in place; None: whether ``stream`` is a terminal.
        clock: seconds, monotonic.
    """

    def __init__(
        self,
        stream: TextIO,
        *,
        every_s: float | None = None,
        tty: bool | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.stream = stream
        self.tty = is_terminal(stream) if tty is None else tty
        self.every_s = every_s if every_s is not None else (TTY_EVERY_S if self.tty else PLAIN_EVERY_S)
        self.clock = clock
        self._next = clock() + self.every_s
        self._open = 0  # characters of a redrawn line on the terminal now (0: none)

    def due(self) -> bool:
        """Whether the next line is due (every ``every_s`` after the last one, or after start)."""
        return self.clock() >= self._next

    def show(self, text: str) -> None:
        """Print ``text`` as the progress line now (redrawn over the last one on a terminal)."""
        if self.tty:
            pad = " " * max(0, self._open - len(text))  # wipe what a longer last line left
            self.stream.write("\r" + text + pad)
            self._open = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._next = self.clock() + self.every_s

    def note(self, text: str) -> None:
        """Print ``text`` on a line of its own (after the redrawn line, which the next show redraws)."""
        self.stream.write(("\n" if self._open else "") + text + "\n")
        self.stream.flush()
        self._open = 0

    def close(self) -> None:
        """End a redrawn line with a newline, so that what follows starts on a line of its own."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = 0
