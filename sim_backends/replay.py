"""The replay backend (``[backend] kind = "replay"``): a recording's sensor readings, tick by tick.

Each ``read()`` returns the next recorded tick of the rig (``hil/<rig>/telemetry``) as a
:class:`~hil.core.backend.Reading`: its ``t`` (the recorded loop clock, s) and its sensor fields in
the order of the backend's spec, which is the recording's (names and units from the rig's
``status``, else the ticks' field names; null is NaN). The loop runs on them as on a rig: filter,
task, learner, safety supervisor. ``write()`` applies nothing (the replay is open loop): it
records how far each command is from the one recorded for that tick (:meth:`ReplayBackend.stats`).

What the rig saw is what the filter sees: :meth:`ReplayBackend.held_command_V` is the command the
rig held while the reading was taken (the recorded ``command`` of the tick before), and the session
gives the filter that instead of the replay's own last command, so that a replay whose commands
differ from the recorded ones still estimates from the recorded history.

A replay runs in lockstep only: on ``open()`` the virtual clock jumps to the first recorded ``t``
(so the loop's deadlines follow the recorded period), and after the last tick ``read()`` raises
:class:`~hil.core.backend.RecordingEnded`, which the session turns into the stop reason
``recording_ended``. Only the rig's first run is played: a tick whose ``tick`` or ``t`` goes back
is a restarted daemon, whose filter and learner started over where the replay's cannot.

The tick does not carry the backend's frame age or its own faults (``stale``, ``rig_fault``):
readings are replayed fresh and fault-free, so trips that came from those are not reproduced.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Generator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.common.errors import BackendError, RecordingError
from hil.config.replay import ReplayBackendConfig
from hil.core.backend import (
    BackendSpec,
    ChannelSpec,
    Command,
    Fault,
    Reading,
    RecordingEnded,
    SimulatedBackend,
)
from hil.core.clock import Clock
from sim_backends.recording import RecordingReader, RigRecording, Scan, number, scan, tick_time, ticks

MATCH_V = 1e-9  # a command this close to the recorded one counts as the same (stats only)
ACTUATOR = ChannelSpec("motor_voltage_V", "V", -math.inf, math.inf, 0.0)  # logged, never applied


class ReplayBackend(SimulatedBackend):
    """A recording of one rig, played tick by tick (see the module docstring).

    Args:
        config: the ``[backend]`` section (``recording`` already resolved against the config file).
        recording: what :func:`sim_backends.recording.scan` found of the rig to play.
        clock: the loop's clock (a virtual one: lockstep).
    """

    def __init__(self, config: ReplayBackendConfig, recording: RigRecording, *, clock: Clock) -> None:
        self.config = config
        self.path = Path(config.recording)
        self.recording = recording
        self.rig_kind = recording.rig_kind
        self.spec = BackendSpec(
            sensors=tuple(ChannelSpec(name, unit, -math.inf, math.inf) for name, unit in recording.sensors),
            actuators=(ACTUATOR,),
        )
        self._names = tuple(name for name, _unit in recording.sensors)
        self._clock = clock
        self._reader: RecordingReader | None = None
        self._ticks: Generator[dict[str, Any], None, None] | None = None
        self._opened = False
        self._held_V = 0.0  # what the rig held while the current reading was taken, V
        self._recorded_V = 0.0  # the recorded command of the tick just read, V
        self.played = 0
        """Ticks read so far."""
        self.written = 0
        self.differing = 0
        """Commands written that were more than :data:`MATCH_V` from the recorded command."""
        self.max_difference_V = 0.0
        self.last_command: Command | None = None
        """The last command written (logged: the replay drives nothing)."""

    # -- contract ------------------------------------------------------------------------------
    def open(self) -> None:
        self._start()
        self._opened = True
        start = self.recording.first_t
        if getattr(self._clock, "virtual", False) and math.isfinite(start):
            self._clock.sleep_until(start)  # lockstep time follows the recording's from here

    def read(self) -> Reading:
        if not self._opened or self._ticks is None:
            raise BackendError("replay: read() before open()")
        tick = next(self._ticks, None)
        if tick is None:
            raise RecordingEnded(f"{self.path}: all {self.played} ticks of rig {self.recording.rig!r} played")
        when = tick_time(tick)
        assert when is not None  # ticks() yields ticks only
        self._held_V = self._recorded_V
        recorded = number(tick.get("command"))
        # A command that is no number was no voltage on the wire: the safe state, 0 V, was.
        self._recorded_V = recorded if math.isfinite(recorded) else 0.0
        self.played += 1
        return Reading(when[0], np.array([number(tick.get(name)) for name in self._names], dtype=float))

    def write(self, command: Command) -> None:
        if not self._opened:
            raise BackendError("replay: write() before open()")
        self.written += 1
        self.last_command = command
        u = float(command.values[0]) if command.enable else 0.0
        difference = abs(u - self._recorded_V)
        if not difference <= MATCH_V:  # NaN included
            self.differing += 1
        if difference > self.max_difference_V or math.isnan(difference):
            self.max_difference_V = difference

    def safe(self) -> None:
        """Nothing to put in a safe state: a replay drives nothing."""

    def close(self) -> None:
        if self._ticks is not None:
            self._ticks.close()  # closes the file
        self._ticks = None
        self._opened = False

    # -- what a replay adds ----------------------------------------------------------------------
    def held_command_V(self) -> float:
        """The command the rig held while the current reading was taken: the recorded ``command``
        of the tick before it (0 V before the first), V."""
        return self._held_V

    def check_rig_kind(self, kind: str) -> None:
        """Refuse to be the backend of a ``kind`` rig if the recording is of another rig kind.

        Raises:
            RecordingError: one line naming the recording, its rig kind and where that came from.
        """
        if self.rig_kind is not None and self.rig_kind != kind:
            raise RecordingError(
                f"{self.path}: a recording of a {self.rig_kind} rig ({self.recording.rig!r}, by its "
                f"{self.recording.rig_kind_from}), but this config's rig.kind is {kind!r}"
            )

    def stats(self) -> dict[str, Any]:
        """What was played (the run summary's ``backend_stats``)."""
        rec = self.recording
        reader = self._reader
        return {
            "recording": str(self.path),
            "rig": rec.rig,
            "ticks_played": self.played,
            "ticks_recorded": rec.ticks,
            "commands_written": self.written,
            "commands_differing": self.differing,
            "max_command_difference_V": self.max_difference_V,
            "truncated": reader.truncated if reader is not None else None,
            "skipped_messages": reader.skipped if reader is not None else 0,
        }

    # -- SimulatedBackend ------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Nothing to integrate: the recording is the rig."""

    def reset(self, seed: int | None = None) -> None:
        """Start again from the recording's first tick."""
        if self._opened:
            self._start()
        self._held_V = self._recorded_V = 0.0
        self.played = self.written = self.differing = 0
        self.max_difference_V = 0.0

    def inject(self, fault: Fault) -> None:
        raise BackendError("replay: no faults can be injected into a recording (they are in it or not)")

    @property
    def truth(self) -> dict[str, float]:
        return {}  # a recording holds no truth, only readings

    def _start(self) -> None:
        if self._ticks is not None:
            self._ticks.close()
        self._reader = RecordingReader(self.path)
        self._ticks = ticks(self._reader, self.recording.rig, first_run_only=True)


def notes(found: Scan, recording: RigRecording) -> list[str]:
    """One line each for what a replay of ``recording`` leaves out: a truncated file, skipped
    messages, a restarted daemon's later runs."""
    reader = found.reader
    out = []
    if reader.truncated is not None:
        out.append(
            f"{reader.path}: truncated or corrupt after byte {reader.read_bytes} of {reader.size_bytes} "
            f"({reader.truncated}): replaying the {recording.ticks} ticks before it"
        )
    if reader.skipped:
        out.append(f"{reader.path}: {reader.skipped} messages skipped (not JSON objects, or too large)")
    if recording.runs > 1:
        out.append(
            f"{reader.path}: rig {recording.rig!r} restarted {recording.runs - 1} times in the recording: "
            f"replaying its first run ({recording.ticks} of {recording.ticks_total} ticks)"
        )
    return out


def create_replay(
    config: ReplayBackendConfig, *, clock: Clock, seed: int = 0, announce: TextIO | None = None
) -> ReplayBackend:
    """The replay of ``config.recording`` (the backend registered as ``replay``); ``seed`` is unused
    (a recording draws nothing); ``announce`` (None: stderr) gets one warning line for each of
    :func:`notes`.

    Raises:
        BackendError: on a clock that is not virtual (a replay runs in lockstep).
        RecordingError: one line: the recording is missing or not MCAP, holds no ticks of the rig
            (or of several rigs and ``config.rig`` is unset), or ticks without sensor fields.
    """
    if not getattr(clock, "virtual", False):
        raise BackendError(
            "replay: a recording plays in lockstep only (hil run CONFIG --lockstep, hil replay run)"
        )
    found = scan(Path(config.recording))
    recording = found.select(config.rig)
    if not recording.sensors:
        raise RecordingError(
            f"{found.reader.path}: the ticks of rig {recording.rig!r} carry no sensor fields (ticks of "
            "the older form, with an unnamed obs array, are not replayed)"
        )
    for line in notes(found, recording):
        print(f"hil: warning: {line}", file=announce or sys.stderr, flush=True)
    return ReplayBackend(config, recording, clock=clock)


__all__ = ["ReplayBackend", "create_replay", "notes"]
