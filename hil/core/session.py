"""One run of a rig: the tick of docs/architecture.md, stop conditions, checkpoints and the summary.

Per tick (each stage timed)::

    read    reading = backend.read()
    filter  state = filter.update(reading, held command)
    learn   evaluation = task.evaluate(state); learner.learn(...) for the last action;
            then the next request: the task's recovery voltage or learner.act(state) * gain
    safety  decision = safety.check(request, state)
    write   backend.write(command)
    publish telemetry.publish_tick(...) into a bounded queue (and the dashboard's live feed)

A failure (eq. 19) ends an episode: its length in ticks is recorded (seed 000 Fig. 12), the learner
ends its episode, and the task's recovery drives the ball out of the failure zone before the
learner takes over again. The run is "balanced" once the learner has kept the ball off the ends
for ``stop_when_balanced`` consecutive ticks.

Why one module of ~800 lines: :class:`Session` is one object, the run's owner on the loop thread;
its mode, e-stop latch, checkpoint schedule, counters and summary are one state that every method
reads or writes. Split into mixins it would still be that object, with its state in no single file.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError, HilError, LearnerStateError
from hil.common.progress import ProgressLine, TickRate
from hil.core import numerics
from hil.core.backend import Command, Reading, RecordingEnded
from hil.core.checkpoint import CheckpointStore, first_nonfinite, layout_mismatch
from hil.core.clock import Clock
from hil.core.control import CommandInbox, LiveFeed, RemoteCommand
from hil.core.filters import State
from hil.core.loop import STAGES, FixedRateLoop
from hil.core.ports import Notifier, TelemetrySink
from hil.core.rig import Rig
from hil.core.safety import Decision
from hil.core.tasks.beam import RecoveryTimeout
from learners.base import LearnerStateError as _LearnerStateMismatch

CONTROL_MODES = ("inactive", "active", "fault", "estop")
"""The daemon's control mode (the telemetry ``mode`` of docs/icd.md) and its lifecycle:

* ``inactive`` until the first good sensor read (and after the run): the safe command;
* ``active``: the learner's commands go to the rig (through the safety supervisor);
* ``fault`` when the rig or its link is in trouble: the safe command, and it stays so until an
  explicit clear (``[lifecycle] resume_after_fault = "clear"``, the default) or until the trouble is
  gone (``"auto"``);
* ``estop`` while the e-stop is latched: the safe command until an explicit clear.

Actuator commands only while active; every transition is an event (and on Zenoh)."""
FAULT_TRIPS = frozenset({"rig", "stale", "implausible", "nonfinite_state"})
ESTOP_MARKER = "ESTOP"  # in the checkpoint directory while an e-stop is latched
WATCHDOG_LATE_PERIODS = 10  # a tick this many periods late is not "keeping time": no WATCHDOG=1
MODE_HISTORY = 200  # mode transitions kept for the summary (the full history goes to events)

STAMP_BATCH = 2048  # ticks of stage time stamps buffered before binning (one list append per tick)


@dataclass
class RunOptions:
    """How long to run and what to do along the way.

    Attributes:
        seed: seeds the simulated backend and the learner.
        lockstep: virtual time, as fast as the CPU allows (simulated backends only).
        max_ticks: stop after this many ticks.
        duration_s: stop after this much loop time (rig time in lockstep), s.
        stop_when_balanced: stop once the learner has run this many ticks without a failure.
        max_failures: stop after this many failures.
        resume: load the newest checkpoint before starting.
        checkpoints: whether to write checkpoints at all.
        progress: stream for the live progress line (None: quiet): redrawn in place on a terminal,
            plain lines elsewhere (a pipe, a log).
        progress_every_s: wall time between progress lines, s; None: 0.5 s on a terminal, 5 s
            elsewhere.
        announce: stream for one-line notices (resumed from a checkpoint), also when quiet.
        record_trace: keep a per-tick trace (true and estimated state, command) for plots.
        close_learner: stop the learner's background work when the run ends (an experiment that
            hands the learner on to its next run says False and closes it itself).
    """

    seed: int = 0
    lockstep: bool = False
    max_ticks: int | None = None
    duration_s: float | None = None
    stop_when_balanced: int | None = None
    max_failures: int | None = None
    resume: bool = True
    checkpoints: bool = True
    progress: TextIO | None = None
    progress_every_s: float | None = None
    announce: TextIO | None = None
    record_trace: bool = False
    close_learner: bool = True


@dataclass
class Progress:
    """Learning progress; saved in checkpoints so a restarted daemon continues its counts."""

    ticks: int = 0
    failures: int = 0
    run_ticks: int = 0  # learner-controlled ticks since the last failure
    longest_run_ticks: int = 0
    episode_ticks: list[int] = field(default_factory=list)  # steps before each failure (Fig. 12)

    def to_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "failures": self.failures,
            "run_ticks": self.run_ticks,
            "longest_run_ticks": self.longest_run_ticks,
            "episode_ticks": np.asarray(self.episode_ticks, dtype=np.int64),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Progress:
        return cls(
            ticks=int(d["ticks"]),
            failures=int(d["failures"]),
            run_ticks=int(d["run_ticks"]),
            longest_run_ticks=int(d["longest_run_ticks"]),
            episode_ticks=[int(v) for v in np.asarray(d["episode_ticks"]).tolist()],
        )


class Session:
    """Runs a :class:`~hil.core.rig.Rig` on a loop until a stop condition; see the module docstring.

    Args:
        rig: the assembled rig.
        clock: the loop's clock (the one the backend was built with).
        options: stop conditions and extras.
        checkpoint_dir: where checkpoints go (None: no checkpoints).
        on_event: called with (kind, detail) for failures, trips, checkpoints, mode changes.
        telemetry: where ticks and events are published (and remote commands come from).
        command_source: the request (V) at rig time t (s) instead of the learner's (an
            identification signal): the learner neither acts nor learns; task and safety stay.
    """

    def __init__(
        self,
        rig: Rig,
        clock: Clock,
        options: RunOptions,
        checkpoint_dir: Path | None = None,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
        telemetry: TelemetrySink | None = None,
        command_source: Callable[[float], float] | None = None,
        feed: LiveFeed | None = None,
        notifier: Notifier | None = None,
    ) -> None:
        self.rig = rig
        self.notifier = notifier if notifier is not None and notifier.enabled else None
        self._ready_sent = False
        self._next_watchdog_s = 0.0
        self._next_status_s = 0.0
        self._latch_faults = rig.config.lifecycle.resume_after_fault == "clear"
        self._fault_latched = False
        self.telemetry = telemetry
        # An identification signal (hil experiment excite): the request at rig time t, V, instead of
        # the learner's action; the learner neither acts nor learns, the task and safety stay.
        self.command_source = command_source
        self.feed = feed
        spec = rig.backend.spec
        # (name, unit) of the reading's values and of the estimate: telemetry names each by them.
        self.sensor_channels: tuple[tuple[str, str], ...] = tuple((c.name, c.unit) for c in spec.sensors)
        self.state_channels: tuple[tuple[str, str], ...] = rig.filter.state_channels(spec.sensors)
        if telemetry is not None:
            telemetry.describe(self.sensor_channels, self.state_channels)
        self.last_tick_s = math.nan  # time.monotonic() at the end of the last tick (health checks)
        self.inbox = telemetry.inbox if telemetry is not None else CommandInbox()
        self.learning = True  # remote command "learning off" freezes the learner's weights
        self._reward = math.nan
        self._failure = False
        self._episode_return = 0.0
        self.started_s = time.monotonic()  # when the session was made (uptime), s on time.monotonic
        self.clock = clock
        self.options = options
        self.loop = FixedRateLoop(
            rig.config.rig.period_s, clock, busy=getattr(rig.learner, "background_busy", None)
        )
        self.progress = Progress()
        self.session_failures = 0
        self.session_ticks = 0
        self.balanced = False
        self.stop_reason = ""
        # The most recent events (a daemon runs for weeks: the full history goes to telemetry/logs).
        self.events: deque[tuple[float, str, dict[str, Any]]] = deque(maxlen=1000)
        self._on_event = on_event
        self._held_V = 0.0  # the voltage on the wire since the last write (the filter's input)
        # A replay (sim_backends/replay.py) knows what the recorded rig held: the filter sees that.
        self._recorded_hold: Callable[[], float] | None = getattr(rig.backend, "held_command_V", None)
        # A learner that wants the task's MDP state (the hybrid's "t_ok reaches 3 s") gets it.
        self._observe = getattr(rig.learner, "observe", None) if hasattr(rig.task, "mdp_state") else None
        self._pending = False  # the learner acted last tick and awaits its reinforcement
        self._fault: str | None = None
        self.mode = "inactive"
        self.mode_ticks: Counter[str] = Counter()
        self.mode_changes: deque[dict[str, Any]] = deque(maxlen=MODE_HISTORY)
        self.trace: list[tuple[float, ...]] = []
        self.trace_columns: list[str] = []
        self._stamps: list[tuple[int, ...]] = []  # per-tick stage boundaries, ns; binned in batches
        self.checkpoints: CheckpointStore | None = None
        self.checkpoint_info: dict[str, Any] = {
            "resumed_from": None,
            "last": None,
            "written": 0,
            "corrupt": [],
        }
        # An e-stop outlives the process: a marker next to the checkpoints, removed by a clear, so a
        # daemon restarted by systemd (or by hand) comes back e-stopped, not driving.
        self._estop_marker = checkpoint_dir / ESTOP_MARKER if checkpoint_dir is not None else None
        # What could not be written to disk (checkpoint, e-stop marker): /health reports it.
        self.persistence_errors: dict[str, str] = {}
        if checkpoint_dir is not None and options.checkpoints:
            self.checkpoints = CheckpointStore(
                checkpoint_dir, keep=rig.config.checkpoint.keep, on_corrupt=self._report_corrupt
            )
        self._next_checkpoint_s = math.inf
        self._wall_start = 0.0
        self._wall_end = 0.0
        self._progress_line: ProgressLine | None = None
        self._tick_rate = TickRate()  # the progress line's ticks/s: over the last few seconds

    # -- events ----------------------------------------------------------------------------------
    def event(self, kind: str, **detail: Any) -> None:
        """Record an event (and pass it to ``on_event``)."""
        now = self.clock.now()
        self.events.append((now, kind, detail))
        if self._on_event is not None:
            self._on_event(kind, detail)
        if self.telemetry is not None:
            self.telemetry.publish("event", {"t": now, "kind": kind, "detail": detail})

    def _report_corrupt(self, err: CorruptCheckpointError) -> None:
        self.checkpoint_info["corrupt"].append({"path": err.path, "reason": err.reason})
        self.event("checkpoint_corrupt", path=err.path, reason=err.reason)
        if self.options.progress is not None:
            self._say(self.options.progress, f"hil: warning: {err}; using the previous checkpoint")

    # -- checkpoints -----------------------------------------------------------------------------
    def payload(self) -> dict[str, Any]:
        """What a checkpoint holds: learner and filter state, learning progress, identity."""
        cfg = self.rig.config
        return {
            "meta": {"rig": cfg.rig.id, "learner": self.rig.learner.kind, "config": cfg.digest()},
            "learner": self.rig.learner.state_dict(),
            "filter": self.rig.filter.state_dict(),
            "progress": self.progress.to_dict(),
        }

    def resume(self) -> bool:
        """Load the newest valid checkpoint, if any. Returns True when one was loaded.

        Raises:
            LearnerStateError: if the checkpoint belongs to another learner or layout.
        """
        if self.checkpoints is None:
            return False
        found = self.checkpoints.load_latest(validate=self._validate_payload)
        if found is None:
            return False
        payload, info = found
        try:
            self.rig.learner.load_state_dict(payload["learner"])
        except _LearnerStateMismatch as exc:
            raise LearnerStateError(f"{info.path}: {exc} (use --fresh to start over)") from exc
        self.rig.filter.load_state_dict(payload["filter"])
        self.progress = Progress.from_dict(payload["progress"])
        self.checkpoint_info["resumed_from"] = str(info.path)
        self.event("resumed", path=str(info.path), ticks=self.progress.ticks, failures=self.progress.failures)
        if self.options.announce is not None:
            print(
                f"hil: resumed from {info.path} "
                f"({self.progress.ticks} ticks, {self.progress.failures} failures)",
                file=self.options.announce,
                flush=True,
            )
        return True

    def transfer_from(self, path: Path) -> None:
        """Start the learner from another run's checkpoint (a file, or the newest ``*.ckpt`` in a
        folder): e.g. one learned in lockstep on the identified simulator, moved to the rig. Only
        the learner's state comes over (the filter keeps this rig's model; the counts start at 0);
        the summary's ``checkpoint.transferred_from`` says where it came from.

        Raises:
            CheckpointError: no checkpoint there, or it fails its checksum or content checks.
            LearnerStateError: it is another learner's, or of another layout (boxes, rules).
        """
        from hil.core.checkpoint import read_checkpoint

        path = Path(path)
        if path.is_dir():
            files = sorted(path.glob("*.ckpt"))
            if not files:
                raise CheckpointError(f"{path}: no checkpoint (*.ckpt) in this folder to start from")
            path = files[-1]
        payload = read_checkpoint(path)
        try:
            self._validate_payload(payload, learner_only=True)
        except ValueError as exc:
            raise CheckpointError(f"{path}: cannot start from it: {exc}") from exc
        try:
            self.rig.learner.load_state_dict(payload["learner"])
        except _LearnerStateMismatch as exc:
            raise LearnerStateError(f"{path}: {exc}") from exc
        meta_raw = payload.get("meta")
        meta: dict[str, Any] = meta_raw if isinstance(meta_raw, dict) else {}
        progress = payload["progress"]
        origin = {
            "path": str(path),
            "rig": meta.get("rig"),
            "config": meta.get("config"),
            "ticks": progress.get("ticks"),
            "failures": progress.get("failures"),
        }
        self.checkpoint_info["transferred_from"] = origin
        self.event("transferred", **origin)
        if self.options.announce is not None:
            print(
                f"hil: learner from {path} (rig {origin['rig']}, {origin['ticks']} ticks, "
                f"{origin['failures']} failures)",
                file=self.options.announce,
                flush=True,
            )

    def _validate_payload(self, payload: dict[str, Any], *, learner_only: bool = False) -> None:
        """Refuse (``ValueError``) a checkpoint whose checksum is right but whose content this rig
        cannot use: a missing section, a NaN or infinity anywhere, learner arrays of other shapes
        than this learner's, a filter state or progress that does not load. A checkpoint of another
        learner kind passes, so that ``load_state_dict`` reports it as the operator's mistake."""
        for section in ("learner", "filter", "progress"):
            if not isinstance(payload.get(section), dict):
                raise ValueError(f"no {section!r} section")
        bad = first_nonfinite(payload["learner"].get("arrays", {}), "learner.arrays") or first_nonfinite(
            {k: payload[k] for k in ("learner", "filter", "progress")}, allow_inf=True
        )
        if bad is not None:
            raise ValueError(f"{bad} is not finite")
        learner = self.rig.learner
        state = payload["learner"]
        if state.get("kind") == learner.kind and state.get("version") == getattr(learner, "version", None):
            own = {name: np.asarray(v) for name, v in learner.parameters().items()}
            wrong = layout_mismatch(own, state.get("arrays"), "learner.arrays")
            if wrong is not None:
                raise ValueError(wrong)
        try:
            if not learner_only:  # a transfer takes the learner alone: the filter is this rig's own
                copy.deepcopy(self.rig.filter).load_state_dict(payload["filter"])
            Progress.from_dict(payload["progress"])
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise ValueError(f"does not load: {type(exc).__name__}: {exc}") from None

    def save_checkpoint(self, reason: str) -> None:
        """Write a checkpoint now; a failure to write is reported, never fatal to the loop."""
        if self.checkpoints is None:
            return
        try:
            info = self.checkpoints.save(self.payload(), created_s=self.clock.now())
        except CheckpointError as exc:
            self.persistence_errors["checkpoint"] = f"checkpoint not written: {exc}"
            self.event("checkpoint_failed", reason=reason, error=str(exc))
            stream = self._warning_stream()
            if stream is not None:
                self._say(stream, f"hil: warning: checkpoint not written: {exc}")
            return
        self.persistence_errors.pop("checkpoint", None)
        self.checkpoint_info["last"] = str(info.path)
        self.checkpoint_info["written"] += 1
        self.event("checkpoint", reason=reason, path=str(info.path))

    # -- the tick --------------------------------------------------------------------------------
    def tick(self, k: int, deadline_s: float) -> bool:
        rig = self.rig
        ns = time.perf_counter_ns
        tel = self.telemetry
        lateness_us = (self.clock.now() - deadline_s) * 1e6
        if self.inbox:
            self._apply_command(self.inbox.take(), k)  # type: ignore[arg-type]
        t0 = ns()
        reading = rig.backend.read()
        if self._recorded_hold is not None:
            self._held_V = self._recorded_hold()
        t1 = ns()
        state = rig.filter.update(reading, self._held_V)
        drift = rig.drift
        if drift is not None:  # the model's fit, from this tick's innovations (hil/core/drift.py)
            for kind, detail in drift.update(state):
                self.event(kind, **detail)
        t2 = ns()
        request = self._decide(state)
        t3 = ns()
        decision = self._lifecycle(k, reading, rig.safety.check(request, state))
        if decision.trips and decision.safe and self._pending:
            # Something other than the learner's action goes on the wire: no credit either way.
            rig.learner.interrupt()
            self._pending = False
        t4 = ns()
        rig.backend.write(Command(np.array((decision.command_V,)), decision.enable))
        self._held_V = decision.command_V if decision.enable else 0.0
        t5 = ns()
        if self.options.record_trace:
            self._record(state, request, decision.command_V)
        feed = self.feed
        if tel is not None or feed is not None:
            obs, filtered = reading.values.tolist(), state.x.tolist()
            command = decision.command_V if decision.enable else 0.0
        if feed is not None:
            feed.append(reading.t, k, obs, filtered, command, self._reward, self.mode)
        if tel is not None:
            tel.publish_tick(
                (
                    reading.t,
                    k,
                    obs,
                    filtered,
                    request,
                    command,
                    self._reward,
                    self._failure,
                    decision.trips,
                    lateness_us,
                    self.loop.last_compute_us,
                    self.mode,
                )
            )
        stamps = self._stamps
        stamps.append((t0, t1, t2, t3, t4, t5, ns()))
        if len(stamps) >= STAMP_BATCH:
            self._flush_stage_times()
        self.progress.ticks += 1
        self.session_ticks += 1
        self.last_tick_s = time.monotonic()
        if self.notifier is not None:
            self._feed_systemd(lateness_us)
        return self._keep_going(state.t)

    def _apply_command(self, cmd: RemoteCommand, k: int) -> None:
        """Apply a remote command at the start of tick ``k`` (before this tick's safety check)."""
        if not cmd.claim():
            return  # its sender gave up waiting and was told it was not applied
        rig = self.rig
        if cmd.kind == "estop":
            self._latch_estop(f"remote e-stop ({cmd.source or 'unknown source'})")
            self.event("estop", source="remote", tick=k)
            cmd.finish(ok=True, tick=k, reason="e-stop latched: the safe command from this tick on")
        elif cmd.kind == "clear":
            was = rig.safety.clear() or (self.mode == "fault" and self._fault_latched)
            self._clear_estop_marker()
            self._fault = None
            self._fault_latched = False
            self.event("estop_cleared", source="remote", tick=k, was_latched=was)
            cmd.finish(ok=True, tick=k, was_latched=was)
        elif cmd.kind == "learning":
            self.learning = cmd.on
            self.event("learning", on=cmd.on, tick=k)
            cmd.finish(ok=True, tick=k, learning=cmd.on)
        elif cmd.kind == "crush":
            press = getattr(rig.backend, "press_crush_button", None)
            if press is None:
                cmd.finish(
                    ok=False,
                    tick=k,
                    reason="this backend has no operator button (a simulator presses its own)",
                )
                return
            press(cmd.on)
            self.event("crush_button", pressed=cmd.on, tick=k)
            cmd.finish(ok=True, tick=k, pressed=cmd.on)
        else:
            cmd.finish(ok=False, tick=k, reason=f"unknown command {cmd.kind!r}")

    def _latch_estop(self, reason: str) -> None:
        """Latch the e-stop now and on disk (it survives a restart until a clear)."""
        self.rig.safety.estop(reason)
        marker = self._estop_marker
        if marker is None or self.options.lockstep:
            return
        try:
            marker.parent.mkdir(parents=True, exist_ok=True)
            tmp = marker.with_name(marker.name + ".tmp")
            tmp.write_text(json.dumps({"reason": reason, "t": time.time()}) + "\n")
            os.replace(tmp, marker)
        except OSError as exc:  # the latch in memory holds; say that the one on disk does not
            self._persistence_failed("estop_marker", f"e-stop marker not written: {exc}")
            self.event("estop_marker_failed", error=str(exc))
        else:
            self.persistence_errors.pop("estop_marker", None)

    def _clear_estop_marker(self) -> None:
        if self._estop_marker is not None and not self.options.lockstep:
            try:
                self._estop_marker.unlink(missing_ok=True)
            except OSError as exc:
                self._persistence_failed("estop_marker", f"e-stop marker not removed: {exc}")
                self.event("estop_marker_failed", error=str(exc))
            else:
                self.persistence_errors.pop("estop_marker", None)

    def _warning_stream(self) -> TextIO | None:
        """Where warnings go: the progress stream, or the announce stream under --quiet (systemd's
        unit), so that a daemon that cannot save says so in its log; None for neither."""
        return self.options.progress if self.options.progress is not None else self.options.announce

    def _say(self, stream: TextIO, text: str) -> None:
        """One line on ``stream``; on the progress stream after the line being redrawn, if any."""
        line = self._progress_line
        if line is not None and stream is line.stream:
            line.note(text)
        else:
            print(text, file=stream, flush=True)

    def _persistence_failed(self, what: str, message: str) -> None:
        """Remember (for /health) and say once per kind of trouble that something is not on disk."""
        first = what not in self.persistence_errors
        self.persistence_errors[what] = message
        stream = self._warning_stream()
        if first and stream is not None:
            self._say(stream, f"hil: error: {message}")

    def _restore_estop(self) -> None:
        """Start e-stopped if the previous process was (its marker is still there)."""
        marker = self._estop_marker
        if marker is None or self.options.lockstep or not marker.exists():
            return
        try:
            reason = json.loads(marker.read_text()).get("reason", "?")
        except (OSError, ValueError):
            reason = "unreadable marker"
        self.rig.safety.estop(f"e-stopped before the restart: {reason}")
        self.event("estop_restored", reason=reason, marker=str(marker))
        if self.options.announce is not None:
            print(f"hil: still e-stopped from before the restart ({reason}); clear it to drive",
                  file=self.options.announce, flush=True)  # fmt: skip

    def telemetry_stats(self) -> dict[str, Any]:
        """The 1 Hz ``stats`` payload (read from the telemetry thread: plain reads of counters)."""
        loop = self.loop.stats
        p = self.progress
        backend_stats = self.rig.backend.stats() if hasattr(self.rig.backend, "stats") else {}
        rejected = sum(
            v for key, v in backend_stats.items() if key.startswith("rejected_") and isinstance(v, int)
        )
        now = time.monotonic()
        last = getattr(self, "_rate_mark", None)
        self._rate_mark = (now, loop.ticks)
        rate = (loop.ticks - last[1]) / (now - last[0]) if last and now > last[0] else 0.0
        learner_stats = getattr(self.rig.learner, "stats", None)
        return {
            "t": self.clock.now(),
            "ticks": p.ticks,
            "tick_rate_hz": round(rate, 2),
            "failures": p.failures,
            "longest_run_ticks": p.longest_run_ticks,
            "mode": self.mode,
            "learning": self.learning,
            "loop": {"overruns": loop.overruns},  # lateness and compute: the telemetry thread's window
            "frames_rejected": rejected,
            "learner": learner_stats() if callable(learner_stats) else {},
            "model": self.rig.drift.stats() if self.rig.drift is not None else None,
        }

    def telemetry_status(self) -> dict[str, Any]:
        """What the ``status`` query answers besides the rig id, uptime and last stats (docs/icd.md)."""
        return {
            "mode": self.mode,
            "config_digest": self.rig.config.digest(),
            "rig_kind": self.rig.config.rig.kind,
            "learning": self.learning,
            # The names and units of the tick's sensor fields and of its "filtered" entries, in order.
            "sensors": [{"name": name, "unit": unit} for name, unit in self.sensor_channels],
            "state": [{"name": name, "unit": unit} for name, unit in self.state_channels],
        }

    def _lifecycle(self, k: int, reading: Reading, decision: Decision) -> Decision:
        """Move the mode from this tick's reading and safety decision; the decision that may be
        written (the safe one whenever the mode is not active)."""
        trouble = not decision.enable and not FAULT_TRIPS.isdisjoint(decision.trips)
        previous = self.mode
        if self.rig.safety.estopped:
            mode = "estop"
        elif trouble:
            mode = "inactive" if previous == "inactive" else "fault"
            self._fault_latched = self._latch_faults
        elif previous == "fault" and self._fault_latched:
            mode = "fault"
        else:
            mode = "active"
        self.mode_ticks[mode] += 1
        if mode != previous:
            self._mode_changed(k, reading, decision, previous, mode)
        if mode != "active" and decision.enable:
            return Decision(0.0, False, (*decision.trips, f"mode_{mode}"))
        return decision

    def _mode_changed(self, k: int, reading: Reading, decision: Decision, previous: str, mode: str) -> None:
        change = {
            "tick": k,
            "t": round(reading.t, 6),
            "mode": mode,
            "previous": previous,
            "trips": list(decision.trips),
            "faults": sorted(reading.faults),
            "frame_age_s": reading.frame_age_s if math.isfinite(reading.frame_age_s) else None,
        }
        self.mode = mode
        self.mode_changes.append(change)
        self.event("mode", **change)
        notifier = self.notifier
        if notifier is not None:
            if mode == "active" and not self._ready_sent:
                self._ready_sent = notifier.ready(self._status_line())
            else:
                notifier.status(self._status_line())

    def _status_line(self) -> str:
        p = self.progress
        return f"{self.mode}: {p.ticks} ticks, {p.failures} failures, longest run {p.longest_run_ticks}"

    def _feed_systemd(self, lateness_us: float) -> None:
        """WATCHDOG=1 from the loop while it keeps time (a stalled or hopelessly late loop stops
        feeding it, and systemd restarts the daemon); a STATUS= line now and then."""
        notifier = self.notifier
        if notifier is None:
            return
        now = time.monotonic()
        if now >= self._next_watchdog_s and lateness_us < WATCHDOG_LATE_PERIODS * self.loop.period_s * 1e6:
            notifier.watchdog()
            self._next_watchdog_s = now + notifier.watchdog_interval_s
        if now >= self._next_status_s:
            notifier.status(self._status_line())
            self._next_status_s = now + self.rig.config.lifecycle.status_every_s

    def _flush_stage_times(self) -> None:
        """Bin the buffered stage time stamps (one tuple per tick) into the stage histograms."""
        if not self._stamps:
            return
        stamps = np.asarray(self._stamps, dtype=np.int64)
        self._stamps.clear()
        durations_us = np.diff(stamps, axis=1) * 1e-3
        for i, name in enumerate(STAGES):
            self.loop.stats.stages[name].record_many(durations_us[:, i])

    def _decide(self, state: State) -> float:
        """Learn from the last action, then choose the next request (V)."""
        rig = self.rig
        task = rig.task
        progress = self.progress
        evaluation = task.evaluate(state, self._held_V)
        observation = task.observation(state)
        self._reward = evaluation.reinforcement
        self._failure = evaluation.failure
        if self._pending:
            if self.learning and self.command_source is None:
                rig.learner.learn(evaluation.reinforcement, observation, evaluation.failure)
            self._pending = False
            self._episode_return += evaluation.reinforcement
            if self._observe is not None:
                self._observe(task.mdp_state, task.time_in_state_s)  # type: ignore[attr-defined]
            if evaluation.failure:
                progress.failures += 1
                self.session_failures += 1
                progress.episode_ticks.append(progress.run_ticks)
                self.event(
                    "failure", index=progress.failures, ticks=progress.run_ticks, cause=evaluation.cause
                )
                if self.telemetry is not None:
                    self.telemetry.publish(
                        "episode",
                        {
                            "index": progress.failures,
                            "ticks": progress.run_ticks,
                            "return": self._episode_return,
                            "cause": evaluation.cause,
                        },
                    )
                self._episode_return = 0.0
                if self.feed is not None:
                    self.feed.episode(progress.run_ticks)
                progress.run_ticks = 0
                task.begin_recovery(evaluation, state.t)
            else:
                progress.run_ticks += 1
                if progress.run_ticks > progress.longest_run_ticks:
                    progress.longest_run_ticks = progress.run_ticks
        elif evaluation.failure and not task.recovering:
            task.begin_recovery(evaluation, state.t)  # e.g. started (or placed) in a failure zone
        if task.recovering:
            try:
                voltage = task.recovery_command(state)
            except RecoveryTimeout as exc:
                self._fault = str(exc)
                self._latch_estop(f"recovery timeout: {exc}")
                self.event("fault", reason=str(exc))
                return 0.0
            if voltage is not None:
                return voltage
            self.event("recovered", t=state.t)
        if rig.safety.estopped:
            return 0.0
        self._pending = True
        if self.command_source is not None:
            return self.command_source(state.t)
        return task.command_from_action(rig.learner.act(observation))

    def _record(self, state: State, request: float, command: float) -> None:
        """One trace row: time, request, command, recovering, then the backend's truth, the
        filtered state and the raw reading (column names in :attr:`trace_columns`)."""
        backend = self.rig.backend
        truth = backend.truth if hasattr(backend, "truth") else {}
        if not self.trace_columns:
            spec = backend.spec
            self.trace_columns = (
                ["t", "request_V", "command_V", "recovering"]
                + [f"truth.{k}" for k in truth]
                + [f"est.{i}" for i in range(len(state.x))]
                + [f"raw.{c.name}" for c in spec.sensors]
            )
        self.trace.append(
            (
                state.t,
                request,
                command,
                1.0 if self.rig.task.recovering else 0.0,
                *(float(v) for v in truth.values()),
                *state.x.tolist(),
                *state.reading.values.tolist(),
            )
        )

    def trace_column(self, name: str) -> list[float]:
        """One column of the trace by name (see :attr:`trace_columns`)."""
        i = self.trace_columns.index(name)
        return [row[i] for row in self.trace]

    def _keep_going(self, t: float) -> bool:
        opts = self.options
        p = self.progress
        if opts.stop_when_balanced is not None and p.run_ticks >= opts.stop_when_balanced:
            self.balanced = True
            self.stop_reason = "balanced"
            return False
        if opts.max_failures is not None and self.session_failures >= opts.max_failures:
            self.stop_reason = "max_failures"
            return False
        if opts.max_ticks is not None and self.session_ticks >= opts.max_ticks:
            self.stop_reason = "ticks"
            return False
        # The tick at t covers [t, t + period): a 10 s run at 50 ms is ticks 0..199.
        if opts.duration_s is not None and t + self.loop.period_s - self._t_start >= opts.duration_s - 1e-9:
            self.stop_reason = "duration"
            return False
        if self._fault is not None and opts.lockstep:
            self.stop_reason = "fault"
            return False
        if self._checkpoint_clock() >= self._next_checkpoint_s:
            self.save_checkpoint("periodic")
            self._next_checkpoint_s = self._checkpoint_clock() + self.rig.config.checkpoint.every_s
        line = self._progress_line
        if line is not None and line.due():
            self._print_progress(line)
        return True

    @property
    def control_label(self) -> str:
        """The control mode as the progress line names it: ``learning`` or ``frozen`` (remote
        "learning off") while active, ``exciting`` while an identification signal drives the rig,
        else the mode (``inactive``, ``fault``, ``estop``)."""
        if self.mode == "active":
            if self.command_source is not None:
                return "exciting"
            return "learning" if self.learning else "frozen"
        return self.mode

    def progress_text(self, rate: float | None) -> str:
        """The progress line: control mode, ticks and failures (across restarts), the current and the
        longest run, and ``rate`` (ticks/s over the last few seconds; None: not known yet)."""
        p = self.progress
        shown = "-" if rate is None else f"{rate:.1f}" if rate < 1000 else f"{rate:.0f}"
        return (
            f"{self.control_label:<8} {p.ticks:>7} ticks {p.failures:>5} failures  run {p.run_ticks:>5}  "
            f"longest {p.longest_run_ticks:>5}  {shown:>5} ticks/s"
        )

    def _print_progress(self, line: ProgressLine) -> None:
        self._tick_rate.mark(self.session_ticks)
        line.show(self.progress_text(self._tick_rate.rate()))

    # -- the run ---------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Open the backend, run until a stop condition, put the rig in its safe state, summarise."""
        rig = self.rig
        if self.options.resume:
            self.resume()
        self._restore_estop()
        rig.backend.open()  # a backend that cannot open raises here, before anything was driven
        self.mode = "inactive"  # until the first good sensor read
        try:
            self._t_start = self.clock.now()
            self._next_checkpoint_s = self._checkpoint_clock() + rig.config.checkpoint.every_s
            self._wall_start = time.perf_counter()
            opts = self.options
            if opts.progress is not None:
                self._progress_line = ProgressLine(opts.progress, every_s=opts.progress_every_s)
                self._tick_rate.mark(self.session_ticks)
            try:
                self.loop.run(self.tick)
            except RecordingEnded:  # a replay has played its whole recording
                self.stop_reason = "recording_ended"
            if self.loop.stopping and not self.stop_reason:
                self.stop_reason = "signal"
        except HilError as exc:
            self.stop_reason = "error"
            self._fault = str(exc)
            self.event("fault", reason=str(exc))
            raise
        finally:
            self._wall_end = time.perf_counter()
            line = self._progress_line
            if line is not None:  # the last line shows the mode the loop stopped in
                self._print_progress(line)
                line.close()
                self._progress_line = None
            if self.notifier is not None:
                self.notifier.stopping(f"stopping: {self.stop_reason or 'error'}")
            self.mode = "inactive"
            rig.backend.safe()
            rig.backend.close()
            if self.options.close_learner:
                rig.learner.close()
            self.save_checkpoint("exit")
        return self.summary()

    def _checkpoint_clock(self) -> float:
        """Periodic checkpoints follow loop time on a rig, but wall time in lockstep: virtual time
        runs hundreds of times faster, and a checkpoint per virtual minute would spend the run
        on fsync while protecting nothing more."""
        return time.perf_counter() if self.options.lockstep else self.clock.now()

    def stop(self) -> None:
        """Stop after the tick in progress (safe to call from a signal handler)."""
        self.loop.stop()

    def summary(self) -> dict[str, Any]:
        """The run summary (the keys the README lists under the run summary)."""
        self._flush_stage_times()
        cfg = self.rig.config
        wall = max(self._wall_end - self._wall_start, 1e-9)
        loop = self.loop.stats.to_dict()
        p = self.progress
        return {
            "rig": cfg.rig.id,
            "backend": cfg.backend.kind + (f":{cfg.backend.model}" if hasattr(cfg.backend, "model") else ""),
            "learner": self.rig.learner.kind,
            "filter": cfg.filter.kind,
            "core": numerics.core(),
            "seed": self.options.seed,
            "mode": "lockstep" if self.options.lockstep else "realtime",
            "ticks": self.session_ticks,
            "failures": self.session_failures,
            "balanced": self.balanced,
            "longest_run_ticks": p.longest_run_ticks,
            "final_run_ticks": p.run_ticks,
            "stop_reason": self.stop_reason,
            "fault": self._fault,
            "wall_s": round(wall, 3),
            "ticks_per_s": round(self.session_ticks / wall, 1),
            "rig_time_s": round(self.session_ticks * cfg.rig.period_s, 3),
            "loop": loop,
            "safety": {
                "trips": int(sum(self.rig.safety.trips.values())),
                "by_kind": dict(self.rig.safety.trips),
            },
            "control_mode": {
                "ticks": dict(self.mode_ticks),
                "changes": list(self.mode_changes),
            },
            "backend_stats": self.rig.backend.stats() if hasattr(self.rig.backend, "stats") else {},
            "filter_rejected": self.rig.filter.rejected_total,
            "totals": {"ticks": p.ticks, "failures": p.failures},
            "episode_ticks": list(p.episode_ticks[-self.session_failures :]) if self.session_failures else [],
            "checkpoint": dict(self.checkpoint_info),
            "config_digest": cfg.digest(),
        }


def default_progress_stream() -> TextIO | None:
    """stderr when it is a terminal, else None (no carriage-return noise in logs)."""
    return sys.stderr if sys.stderr.isatty() else None
