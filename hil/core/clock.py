"""Clocks: the one place hil reads time.

The loop owns time (docs/architecture.md): every component that needs the time gets a :class:`Clock`
injected. :class:`MonotonicClock` is real time for a rig; :class:`VirtualClock` is lockstep time for
simulated backends, where "sleeping" until a deadline simply moves the clock to it.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A source of time in seconds on a monotonic scale."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, deadline_s: float) -> None:
        """Block (or, for virtual time, jump) until ``now() >= deadline_s``."""
        ...


class MonotonicClock:
    """Real time from ``time.monotonic``; sleeps with the OS timer."""

    virtual = False

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline_s: float) -> None:
        remaining = deadline_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)


class VirtualClock:
    """Lockstep time: starts at ``start_s`` and only moves when told to.

    ``sleep_until`` jumps straight to the deadline, so a loop on this clock runs as fast as the
    CPU allows while every component sees the same time it would on a real rig.
    """

    virtual = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)

    def now(self) -> float:
        return self._now

    def sleep_until(self, deadline_s: float) -> None:
        if deadline_s > self._now:
            self._now = float(deadline_s)

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s`` seconds (must be >= 0).

        Raises:
            ValueError: if ``dt_s`` is negative.
        """
        if dt_s < 0:
            raise ValueError(f"virtual time cannot go backwards (dt_s={dt_s})")
        self._now += dt_s
