"""What the outside world may ask of a running daemon, and how it reaches the loop.

Remote commands come from Zenoh queries (:mod:`hil.telemetry.publisher`) and from the HTTP API
(:mod:`hil.service.api`); both go through one :class:`CommandInbox` that the loop drains at the start of
every tick, so a command takes effect at a tick boundary and is answered with that tick. Nothing
here ever blocks the loop: the loop side of each class is an O(1) deque operation.

:class:`LiveFeed` is the loop's recent history for the dashboard: the last ticks (a ring buffer the
loop appends to) and the episode lengths, read by the web server's thread.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

COMMANDS = ("estop", "clear", "learning", "crush")


@dataclass
class RemoteCommand:
    """A command accepted from outside, waiting for the loop to apply it.

    Attributes:
        kind: one of :data:`COMMANDS`.
        on: for ``learning`` and ``crush``: on or off.
        source: who sent it (``zenoh``, ``http``), for the event log.
        result: set by the loop: ``ok`` (bool), ``tick`` and a ``reason`` or details.
    """

    kind: str
    on: bool = True
    source: str = ""
    result: dict[str, Any] = field(default_factory=dict)
    done: threading.Event = field(default_factory=threading.Event)
    _state: str = "queued"  # queued -> claimed (the loop took it) | cancelled (the sender gave up)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def claim(self) -> bool:
        """The loop takes the command; False if its sender already gave up on it (then skip it)."""
        with self._lock:
            if self._state != "queued":
                return False
            self._state = "claimed"
            return True

    def finish(self, **result: Any) -> None:
        """Called by the loop once applied (or refused)."""
        self.result = result
        self.done.set()

    def wait(self, timeout_s: float) -> dict[str, Any] | None:
        """The result, or None if the loop has not applied it within ``timeout_s``."""
        return self.result if self.done.wait(timeout_s) else None

    def withdraw(self) -> bool:
        """Take the command back if the loop has not taken it yet (True): a sender that tells its
        client "not applied" must not have it applied later. False: the loop has it; its result
        follows within the tick."""
        with self._lock:
            if self._state == "queued":
                self._state = "cancelled"
                return True
            return False

    def result_within(self, timeout_s: float) -> dict[str, Any] | None:
        """Wait up to ``timeout_s`` for the result; None (and the command withdrawn) if the loop
        did not take it in time."""
        result = self.wait(timeout_s)
        if result is None and not self.withdraw():
            result = self.wait(1.0)  # claimed at the last moment: applied within this tick
        return result


class CommandInbox:
    """Commands for the loop, from any thread; the loop takes one per tick at most.

    One per tick keeps a tick's work bounded however many requests arrive; the rest wait their turn.
    """

    def __init__(self) -> None:
        self._queue: deque[RemoteCommand] = deque()

    def submit(self, kind: str, on: bool = True, source: str = "") -> RemoteCommand:
        """Queue a command (any thread). Raises ValueError for an unknown kind."""
        if kind not in COMMANDS:
            raise ValueError(f"unknown command {kind!r} (one of {', '.join(COMMANDS)})")
        cmd = RemoteCommand(kind, on, source)
        self._queue.append(cmd)
        return cmd

    def __bool__(self) -> bool:
        return bool(self._queue)

    def take(self) -> RemoteCommand | None:
        """The oldest waiting command (the loop's thread)."""
        return self._queue.popleft() if self._queue else None

    def cancel_all(self, reason: str) -> None:
        """Answer every waiting command with ``reason`` (the daemon is stopping)."""
        while self._queue:
            self._queue.popleft().finish(ok=False, reason=reason)


class LiveFeed:
    """The last ``capacity`` ticks and the episode lengths, for the dashboard.

    The loop appends (a tuple into a deque with a maximum length: O(1), never blocks); readers
    take a copy with :meth:`since`. ``seq`` counts every tick appended, so a reader asks for what
    is new since the last ``seq`` it saw.
    """

    FIELDS = ("seq", "t", "tick", "obs", "filtered", "command", "reward", "mode")

    def __init__(self, capacity: int = 2048, sensor_names: tuple[str, ...] = ()) -> None:
        self.sensor_names = sensor_names
        self._ticks: deque[tuple[Any, ...]] = deque(maxlen=capacity)
        self.episodes: deque[int] = deque(maxlen=capacity)
        self.episodes_total = 0  # every episode appended, also those the deque has dropped
        self.seq = 0

    def append(self, t: float, tick: int, obs: list[float], filtered: list[float], command: float,
               reward: float, mode: str) -> None:  # fmt: skip
        self.seq += 1
        self._ticks.append((self.seq, t, tick, obs, filtered, command, reward, mode))

    def episode(self, ticks: int) -> None:
        self.episodes.append(ticks)
        self.episodes_total += 1

    def since(self, seq: int, limit: int = 500) -> list[tuple[Any, ...]]:
        """Ticks with a sequence number above ``seq`` (at most the newest ``limit``)."""
        snapshot = list(self._ticks)  # a copy: the loop may append meanwhile
        newer = [row for row in snapshot if row[0] > seq]
        return newer[-limit:]
