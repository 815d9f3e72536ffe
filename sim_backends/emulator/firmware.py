"""What a rig's firmware does, around a simulated rig: the command watchdog, the heartbeat state, the
status bits, and the wire faults an emulator can be told to play.

The firmware is transport-free: a link (:mod:`sim_backends.emulator.links`) turns its sensor samples
into frames and hands it the commands it decoded. Everything is stamped on an injected clock (the
emulator runs on the monotonic clock, shared by every process on the machine, which is what lets a
test compare the rig's and the daemon's times).

Watchdog (docs/icd.md): "the rig zeroes the motor and reports state 3 if no valid command arrives for
200 ms". It is armed by the first valid command (a rig switched on before its host waits in state 1,
ready); the next valid command clears the fault (state 1 with the enable bit clear, 2 with it set).

Fault times count from the first valid command (the moment a host took control), so a fault
``silence:start=2`` hits a session 2 s in however long the host took to start.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.core.backend import Command, Reading, SimulatedBackend

BOOT, READY, RUNNING, FAULT, ESTOP = 0, 1, 2, 3, 4
STATE_NAMES = {BOOT: "boot", READY: "ready", RUNNING: "running", FAULT: "fault", ESTOP: "estop"}
FAULT_WATCHDOG = 1  # fault_code of a watchdog trip

WIRE_FAULT_KINDS = ("silence", "unplug", "frame_loss", "corrupt_crc", "repeat_counter", "stuck")


@dataclass(frozen=True)
class EmulatorFault:
    """A fault the emulated rig plays, from ``start_s`` for ``duration_s`` (s since the first valid command).

    Kinds: ``silence`` (the rig sends nothing: no sensors, no heartbeat), ``frame_loss`` (each sensor
    frame is not sent with probability ``p``), ``corrupt_crc`` (each sensor frame goes out with a
    wrong CRC with probability ``p``), ``repeat_counter`` (each sensor frame is sent twice, the second
    time with the same counter, with probability ``p``), ``stuck`` (``sensor`` keeps the value it had).
    """

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf
    p: float = 1.0
    sensor: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in WIRE_FAULT_KINDS:
            raise ValueError(f"unknown emulator fault {self.kind!r} (one of {', '.join(WIRE_FAULT_KINDS)})")
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"fault {self.kind}: p must be in [0, 1], got {self.p}")
        if self.kind == "stuck" and not self.sensor:
            raise ValueError("fault stuck: needs sensor=NAME")
        if not (self.start_s >= 0 and self.duration_s > 0):
            raise ValueError(f"fault {self.kind}: start must be >= 0 and duration > 0")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s

    @classmethod
    def parse(cls, text: str) -> EmulatorFault:
        """``KIND[:key=value,...]`` with keys start, duration, p, sensor (``silence:start=2,duration=1``).

        Raises:
            ValueError: for an unknown kind or key, or a bad value.
        """
        kind, _, rest = text.partition(":")
        kwargs: dict[str, Any] = {}
        names = {"start": "start_s", "duration": "duration_s", "p": "p", "sensor": "sensor"}
        for item in filter(None, rest.split(",")):
            key, sep, value = item.partition("=")
            if not sep or key not in names:
                raise ValueError(f"fault {text!r}: expected key=value with key in {', '.join(names)}")
            kwargs[names[key]] = value if key == "sensor" else float(value)
        return cls(kind, **kwargs)


@dataclass
class SilenceRecord:
    """How the host answered one ``silence`` or ``unplug`` window (s since the first valid command)."""

    kind: str
    start_s: float
    end_s: float
    safe_after_s: float | None = None
    """From the start of the silence to the first command with the enable bit clear."""
    resumed_after_s: float | None = None
    """From the end of the silence to the first command with the enable bit set."""


@dataclass
class FirmwareStats:
    sensor_frames: int = 0
    heartbeats: int = 0
    frames_lost: int = 0
    frames_corrupted: int = 0
    frames_repeated: int = 0
    commands_valid: int = 0
    commands_enabled: int = 0
    commands_rejected: int = 0
    watchdog_trips: int = 0
    state_changes: list[tuple[float, str]] = field(default_factory=list)


class Firmware:
    """The firmware of one emulated rig around a simulated backend.

    Thread-safe: the link's receiver thread calls :meth:`on_command`, the emulator's timing loop
    calls :meth:`poll` and :meth:`sample`; a lock keeps the simulation consistent between them.

    Args:
        sim: the simulated rig (opened here); it advances on its own clock.
        faults: the wire faults to play.
        watchdog_s: the command watchdog, s.
        rng: draws for the probabilistic faults.
    """

    def __init__(
        self,
        sim: SimulatedBackend,
        faults: tuple[EmulatorFault, ...] = (),
        *,
        watchdog_s: float = 0.2,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.sim = sim
        self.faults = faults
        self.watchdog_s = watchdog_s
        self.rng = rng or np.random.default_rng(0)
        self.stats = FirmwareStats()
        self.silences = [
            SilenceRecord(f.kind, f.start_s, f.start_s + f.duration_s)
            for f in faults
            if f.kind in ("silence", "unplug")
        ]
        self._fault_t0: float | None = None  # the first valid command
        self._lock = threading.Lock()
        self._t0 = 0.0
        self._state = BOOT
        self.fault_code = 0
        self._last_valid_s: float | None = None
        self._voltage = 0.0
        self._stuck = [f for f in faults if f.kind == "stuck"]
        self._stuck_values: dict[int, float] = {}
        self.command_tap: Callable[[float, bool, float], bool | None] | None = None
        """Called with every valid command frame (voltage V, enable, now s) before it is applied:
        the fault matrix's rig-side audit. Returning False drops the frame as if lost on the wire."""

    # -- life cycle ------------------------------------------------------------------------------
    def start(self, now: float) -> None:
        """Power on at ``now`` (the emulator's clock, s): boot, then ready."""
        self.sim.open()
        self._t0 = now
        self._set_state(READY, now)

    def stop(self) -> None:
        with self._lock:
            self.sim.close()

    @property
    def state(self) -> int:
        return self._state

    def elapsed(self, now: float) -> float:
        return now - self._t0

    def _set_state(self, state: int, now: float) -> None:
        if state != self._state:
            self._state = state
            self.stats.state_changes.append((round(self.elapsed(now), 4), STATE_NAMES[state]))

    # -- commands --------------------------------------------------------------------------------
    def on_command(self, voltage: float, enable: bool, now: float) -> None:
        """A valid command frame arrived at ``now``: apply it (the watchdog restarts)."""
        tap = self.command_tap
        if tap is not None and tap(voltage, enable, now) is False:
            return
        with self._lock:
            self.stats.commands_valid += 1
            if enable:
                self.stats.commands_enabled += 1
            self._last_valid_s = now
            if self._fault_t0 is None:
                self._fault_t0 = now
            if self._state in (READY, RUNNING, FAULT):
                self._set_state(RUNNING if enable else READY, now)
                if self._state == READY:
                    self.fault_code = 0
                self._voltage = voltage if enable else 0.0
                self.sim.write(Command(np.array([voltage]), enable))
            t = self.fault_time(now)
            for s in self.silences:
                if s.safe_after_s is None and s.start_s <= t and not enable:
                    s.safe_after_s = round(t - s.start_s, 4)
                answered = s.safe_after_s is not None or s.kind == "unplug"  # unplugged: nothing got through
                if s.resumed_after_s is None and t >= s.end_s and enable and answered:
                    s.resumed_after_s = round(t - s.end_s, 4)

    def on_rejected(self) -> None:
        with self._lock:
            self.stats.commands_rejected += 1

    def poll(self, now: float) -> None:
        """Run the watchdog at ``now``."""
        with self._lock:
            last = self._last_valid_s
            if last is not None and self._state == RUNNING and now - last > self.watchdog_s:
                self.stats.watchdog_trips += 1
                self.fault_code = FAULT_WATCHDOG
                self._set_state(FAULT, now)
                self._voltage = 0.0
                self.sim.safe()  # zero the motor

    # -- what goes out ---------------------------------------------------------------------------
    def fault_time(self, now: float) -> float:
        """Time on the faults' clock: s since the first valid command (-inf before it)."""
        return -math.inf if self._fault_t0 is None else now - self._fault_t0

    def silent(self, now: float) -> bool:
        """True while the rig sends nothing (``silence`` or ``unplug``)."""
        t = self.fault_time(now)
        return any(f.kind in ("silence", "unplug") and f.active(t) for f in self.faults)

    def unplugged(self, now: float) -> bool:
        t = self.fault_time(now)
        return any(f.kind == "unplug" and f.active(t) for f in self.faults)

    def sample(self, now: float) -> Reading:
        """The sensors now (stuck sensors held while their fault is active)."""
        with self._lock:
            reading = self.sim.read()
        t = self.fault_time(now)
        if self._stuck:
            values = reading.values.copy()
            for f in self._stuck:
                i = self.sim.spec.sensor_index(f.sensor or "")
                if f.active(t):
                    values[i] = self._stuck_values.setdefault(i, float(values[i]))
                else:
                    self._stuck_values.pop(i, None)
            reading = reading._replace(values=values)
        return reading

    def frame_fate(self, now: float) -> str:
        """What happens to the next sensor frame: ``send``, ``lose``, ``corrupt`` or ``repeat``."""
        t = self.fault_time(now)
        for f in self.faults:
            if not f.active(t) or f.kind in ("silence", "unplug", "stuck"):
                continue
            if self.rng.random() < f.p:
                return {"frame_loss": "lose", "corrupt_crc": "corrupt", "repeat_counter": "repeat"}[f.kind]
        return "send"

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {
            "state": STATE_NAMES[self._state],
            "sensor_frames": s.sensor_frames,
            "heartbeats": s.heartbeats,
            "frames_lost": s.frames_lost,
            "frames_corrupted": s.frames_corrupted,
            "frames_repeated": s.frames_repeated,
            "commands_valid": s.commands_valid,
            "commands_enabled": s.commands_enabled,
            "commands_rejected": s.commands_rejected,
            "watchdog_trips": s.watchdog_trips,
            "state_changes": s.state_changes[-200:],
            "silences": [vars(r) for r in self.silences],
            "faults": [vars(f) for f in self.faults],
        }
