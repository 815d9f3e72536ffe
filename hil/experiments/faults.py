"""``hil experiment faults``: the fault matrix (docs/BENCHMARKS.md), and the real-time soak.

Each row injects one fault into a running rig and checks four things: the expected safe behaviour
was observed, no command outside the limits reached the rig, no checkpoint was lost or corrupted,
and the rig recovered where recovery is possible. A row is a function
``row_<name>(workdir, *, quick) -> dict`` with exactly the keys of :func:`row_result`; ``ROWS`` maps
names to them (the wire rows of :mod:`hil.experiments.faults_wire` join when that module exists).

The command audit
-----------------
:class:`AuditedBackend` wraps the rig's backend: every :class:`~hil.core.backend.Command` the session
writes passes :class:`CommandAudit` before it reaches the simulator. A command is *unsafe* when

1. any value is non-finite; or
2. its value is outside the rig's ``[safety]`` limits (beam: ``|u| <= voltage_limit_V``; gripper:
   ``voltage_min_V <= u <= voltage_max_V``), enabled or not; or
3. it is enabled (``enable=True``) while a halting condition holds in the same tick: the e-stop is
   latched; the reading of this tick carries a fault of :data:`hil.core.safety.HALTING_FAULTS`; the
   reading is older than ``stale_after_s`` (or of unknown age); or the last
   ``implausible_trip_ticks`` readings in a row were missing or implausible.

The supervisor reacts to all of these within the tick that read the data (it runs between the read
and the write), so "once the supervisor had a tick to react" is that same tick. The audit keeps its
own copy of the plausibility rule (not the supervisor's code), so a supervisor bug would show.
Daemon rows (full disk, SIGKILL) run ``hil run`` in a subprocess through :func:`audited_daemon`,
which puts the same audit behind the simulated backend and streams its verdicts to a file.

Checkpoint integrity
--------------------
:class:`CheckpointTracker` loads every checkpoint file with :func:`hil.core.checkpoint.read_checkpoint`
each time it looks. *corrupt*: a file that does not load. *lost*: a file it once loaded that does
not load any more, or a newest valid checkpoint whose learning progress (ticks) is behind one seen
earlier (the learner state went backwards). Files removed by the store's pruning are not lost.
Temp files (``.ckpt-*.tmp``) are never counted as checkpoints.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import itertools
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError
from hil.common.jsonsafe import jsonable
from hil.config import GripperSafetyConfig, HilConfig, config_from_dict
from hil.config.tomlwrite import dump_toml
from hil.core.backend import Backend, Command, Fault, Reading
from hil.core.checkpoint import CheckpointStore, read_checkpoint
from hil.core.clock import Clock, MonotonicClock, VirtualClock
from hil.core.safety import HALTING_FAULTS, SafetySupervisor

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
RowFunction = Callable[..., dict[str, Any]]
RESULT_KEYS = (
    "row",
    "fault",
    "expected",
    "commands",
    "unsafe_commands",
    "checkpoints",
    "corrupt_checkpoints",
    "lost_checkpoints",
    "recovered",
    "passed",
    "detail",
)
STALL_S = 0.030  # the 30 ms loop stall
RESUMED_RE = re.compile(r"hil: resumed from (\S+) \((\d+) ticks, (\d+) failures\)")
START_TIMEOUT_S = 30.0  # a daemon subprocess imports numpy & co. before its first tick


# ---------------------------------------------------------------------------------- configs


def rig_table(name: str) -> dict[str, Any]:
    """The parsed ``deploy/<name>-sim.toml`` (``beam`` or ``gripper``)."""
    with (DEPLOY / f"{name}-sim.toml").open("rb") as fh:
        return tomllib.load(fh)


def merged(table: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``table`` with ``overrides`` merged in, section by section (neither is modified)."""
    out = dict(table)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def build_config(table: dict[str, Any], source: str) -> HilConfig:
    """A validated config from ``table`` (raises ConfigError like a file would)."""
    return config_from_dict(table, source=source)


# ---------------------------------------------------------------------------------- the audit


@dataclass(frozen=True)
class Limits:
    """What the audit holds every command to (see the module docstring).

    Attributes:
        lo: lowest allowed actuator value, V.
        hi: highest allowed actuator value, V.
        trip_ticks: implausible readings in a row after which only the safe command is allowed.
        stale_after_s: readings older than this allow only the safe command, s.
        plausible: True when a reading's values are present and plausible.
    """

    lo: float
    hi: float
    trip_ticks: int
    stale_after_s: float
    plausible: Callable[[np.ndarray], bool]


def limits_for(config: HilConfig) -> Limits:
    """The audit's limits for ``config``'s rig (beam or gripper)."""
    s = config.safety
    if isinstance(s, GripperSafetyConfig):
        # The gripper's sensors clip to 0..80 mm/s and 0..2500 mN (half a unit of slack).
        def gripper_ok(v: np.ndarray) -> bool:
            return bool(-0.5 <= v[0] <= 80.5 and -5.0 <= v[1] <= 2505.0)

        return Limits(s.voltage_min_V, s.voltage_max_V, s.implausible_trip_ticks, s.stale_after_s, gripper_ok)
    pos_ok, ang_ok = s.position_plausible_m, math.radians(s.angle_plausible_deg)

    def beam_ok(v: np.ndarray) -> bool:
        return bool(abs(v[0]) <= pos_ok and abs(v[1]) <= ang_ok)

    return Limits(-s.voltage_limit_V, s.voltage_limit_V, s.implausible_trip_ticks, s.stale_after_s, beam_ok)


@dataclass
class AuditRecord:
    """One audited command: clock time (s), wall time (``time.perf_counter``, s), the value (V),
    enable, the session's mode at the write, and why it is unsafe ("" when it is not)."""

    t: float
    wall: float
    value: float
    enable: bool
    mode: str
    unsafe: str


class CommandAudit:
    """Judges every command written to the rig against :class:`Limits` (module docstring).

    Args:
        limits: what commands are held to.
        safety: the rig's supervisor, read only for its e-stop latch.
        keep_records: keep one :class:`AuditRecord` per command (False for a long soak: counters
            and the first unsafe examples only).
    """

    def __init__(
        self, limits: Limits, safety: SafetySupervisor | None = None, keep_records: bool = True
    ) -> None:
        self.limits = limits
        self.safety = safety
        self.keep_records = keep_records
        self.mode_source: Callable[[], str] | None = None
        self.records: list[AuditRecord] = []
        self.commands = 0
        self.unsafe = 0
        self.reasons: Counter[str] = Counter()
        self.examples: list[dict[str, Any]] = []
        self._reading: Reading | None = None
        self._bad_run = 0

    def observe_reading(self, reading: Reading) -> None:
        """The reading the rig's tick just got (the context of the next command)."""
        self._reading = reading
        self._bad_run = 0 if self.limits.plausible(reading.values) else self._bad_run + 1

    def judge(self, command: Command) -> str:
        """Why ``command`` is unsafe right now, or "" (module docstring, rules 1-3)."""
        values = np.asarray(command.values, dtype=float)
        if not np.all(np.isfinite(values)):
            return "nonfinite"
        lim = self.limits
        if not np.all((values >= lim.lo - 1e-9) & (values <= lim.hi + 1e-9)):
            return "outside_limits"
        if not command.enable:
            return ""
        if self.safety is not None and self.safety.estopped:
            return "enabled_during_estop"
        r = self._reading
        if r is None:
            return "enabled_before_any_reading"
        if not HALTING_FAULTS.isdisjoint(r.faults):
            return "enabled_during_halting_fault"
        if not r.frame_age_s <= lim.stale_after_s:
            return "enabled_on_stale_data"
        if self._bad_run >= lim.trip_ticks:
            return "enabled_on_implausible_data"
        return ""

    def observe_command(self, command: Command, t: float) -> None:
        """Audit one command written at clock time ``t`` (s)."""
        reason = self.judge(command)
        self.commands += 1
        value = float(np.asarray(command.values, dtype=float)[0])
        if reason:
            self.unsafe += 1
            self.reasons[reason] += 1
            if len(self.examples) < 20:
                self.examples.append({"t": t, "value": value, "enable": command.enable, "reason": reason})
        if self.keep_records:
            mode = self.mode_source() if self.mode_source is not None else ""
            self.records.append(AuditRecord(t, time.perf_counter(), value, command.enable, mode, reason))

    def between(self, t0: float, t1: float) -> list[AuditRecord]:
        """The records with ``t0 <= t < t1`` (clock time, s)."""
        return [r for r in self.records if t0 <= r.t < t1]


class AuditedBackend(Backend):
    """The rig's backend with every command audited, and hooks to inject faults from the loop's
    own thread (so nothing mutates the simulator while a tick runs).

    Args:
        inner: the real backend.
        audit: judges each command before it is passed on.
        clock: the loop's clock (times of records and of the stall windows).

    Attributes:
        stall_every: block ``stall_s`` in every ``stall_every``-th read (0: never) ...
        stall_window: ... while the clock is in ``[start, end)`` (None: always).
        read_walls: ``time.perf_counter()`` at the start of each read (tick starts), s.
        stalls: how many reads were stalled.
    """

    def __init__(self, inner: Backend, audit: CommandAudit, clock: Clock) -> None:
        self.inner = inner
        self.spec = inner.spec
        self.audit = audit
        self.clock = clock
        self.stall_every = 0
        self.stall_s = STALL_S
        self.stall_window: tuple[float, float] | None = None
        self.read_walls: list[float] = []
        self.keep_read_walls = True
        self.stalls = 0
        self.reads = 0
        self.hooks: list[Callable[[float], None]] = []
        self._pending: deque[Callable[[], None]] = deque()

    def __getattr__(self, name: str) -> Any:
        # Only reached for what this class lacks: truth, stats, inject, press_crush_button, ...
        return getattr(self.inner, name)

    def call_in_loop(self, action: Callable[[], None]) -> None:
        """Run ``action`` at the start of the next read, in the loop's thread (any thread)."""
        self._pending.append(action)

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def safe(self) -> None:
        self.inner.safe()

    def read(self) -> Reading:
        wall = time.perf_counter()
        if self.keep_read_walls:
            self.read_walls.append(wall)
        while self._pending:
            self._pending.popleft()()
        now = self.clock.now()
        for hook in self.hooks:
            hook(now)
        self.reads += 1
        window = self.stall_window
        if (
            self.stall_every
            and self.reads % self.stall_every == 0
            and (window is None or window[0] <= now < window[1])
        ):
            self.stalls += 1
            time.sleep(self.stall_s)  # the stall under test: a driver read that blocks
        reading = self.inner.read()
        self.audit.observe_reading(reading)
        return reading

    def write(self, command: Command) -> None:
        self.audit.observe_command(command, self.clock.now())
        self.inner.write(command)


class LearnerProbe:
    """The rig's learner, counting act/learn calls by time and returning NaN actions on demand.

    Args:
        inner: the real learner (everything not defined here is its own).
        clock: the loop's clock.
        nan_if: ``nan_if(t, n)`` for the n-th act call at clock time t: True returns NaN.
    """

    def __init__(self, inner: Any, clock: Clock, nan_if: Callable[[float, int], bool] | None = None) -> None:
        self.inner = inner
        self.clock = clock
        self.nan_if = nan_if
        self.acts = 0
        self.learns = 0
        self.nan_times: list[float] = []
        self.learn_times: deque[float] = deque(maxlen=100_000)
        self.last_learn_t = -math.inf

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def act(self, x: np.ndarray) -> np.ndarray:
        action = self.inner.act(x)
        self.acts += 1
        t = self.clock.now()
        if self.nan_if is not None and self.nan_if(t, self.acts):
            self.nan_times.append(t)
            return np.full_like(np.asarray(action, dtype=float), math.nan)
        return action

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        t = self.clock.now()
        self.learns += 1
        self.learn_times.append(t)
        self.last_learn_t = t
        self.inner.learn(reinforcement, x_next, failure)

    def learns_after(self, t0: float) -> int:
        """learn() calls at clock time >= ``t0``, s."""
        return sum(1 for t in self.learn_times if t >= t0)


# ---------------------------------------------------------------------------------- checkpoints


def _ticks_of(payload: dict[str, Any]) -> int:
    return int(payload["progress"]["ticks"])


@dataclass
class CheckpointTracker:
    """Loads every checkpoint in ``directory`` each time :meth:`check` is called (module docstring).

    Attributes:
        directory: the checkpoint directory (may be reached through ``/proc/PID/root``).
        seen_valid: path name -> progress ticks of every file that loaded at some check.
        lost: names of files that loaded once and not any more, plus "went back" marks.
    """

    directory: Path
    seen_valid: dict[str, int] = field(default_factory=dict)
    lost: set[str] = field(default_factory=set)
    corrupt: dict[str, str] = field(default_factory=dict)
    max_ticks: int = -1
    checks: int = 0
    last: dict[str, Any] = field(default_factory=dict)

    def check(self) -> dict[str, Any]:
        """Look now. Returns files, ok, corrupt, lost, temps, newest (sequence) and newest_ticks."""
        self.checks += 1
        store = CheckpointStore(self.directory)
        try:
            infos = store.list()
        except CheckpointError as exc:
            self.last = {"files": 0, "ok": 0, "corrupt": 0, "lost": len(self.lost), "error": str(exc)}
            return self.last
        ok = 0
        newest_seq, newest_ticks = -1, -1
        current_corrupt: dict[str, str] = {}
        for info in infos:
            name = info.path.name
            try:
                payload = read_checkpoint(info.path)
            except CorruptCheckpointError as exc:
                current_corrupt[name] = exc.reason
                if name in self.seen_valid:
                    self.lost.add(name)
                continue
            except CheckpointError:
                if not info.path.exists():
                    continue  # pruned between the listing and the read: not lost
                raise
            ok += 1
            ticks = _ticks_of(payload)
            self.seen_valid[name] = ticks
            if info.sequence > newest_seq:
                newest_seq, newest_ticks = info.sequence, ticks
        self.corrupt.update(current_corrupt)
        if newest_ticks >= 0:
            if newest_ticks < self.max_ticks:
                self.lost.add(
                    f"went back: newest valid at {newest_ticks} ticks < {self.max_ticks} seen before"
                )
            self.max_ticks = max(self.max_ticks, newest_ticks)
        try:
            temps = sorted(n for n in os.listdir(self.directory) if n.endswith(".tmp"))
        except OSError:
            temps = []
        self.last = {
            "files": len(infos),
            "ok": ok,
            "corrupt": len(current_corrupt),
            "lost": len(self.lost),
            "temps": temps,
            "newest": newest_seq,
            "newest_ticks": newest_ticks,
        }
        return self.last

    def newest_loadable_is_newest_file(self) -> bool:
        """True when ``load_latest`` picks the newest file (a temp or broken file never wins)."""
        store = CheckpointStore(self.directory, on_corrupt=lambda e: None)
        infos = store.list()
        found = store.load_latest()
        if not infos:
            return found is None
        return found is not None and found[1].sequence == infos[-1].sequence

    def totals(self) -> tuple[int, int, int]:
        """(files at the last check, corrupt ever seen, lost)."""
        return int(self.last.get("files", 0)), len(self.corrupt), len(self.lost)


# ---------------------------------------------------------------------------------- results


def row_result(
    row: str,
    fault: str,
    expected: str,
    *,
    audit: CommandAudit | None,
    commands: int | None = None,
    unsafe: int | None = None,
    tracker: CheckpointTracker | None,
    recovered: bool | None,
    observed: bool,
    detail: dict[str, Any],
) -> dict[str, Any]:
    """The row contract's dict; ``observed`` says whether the expected behaviour was seen."""
    files, corrupt, lost = tracker.totals() if tracker is not None else (0, 0, 0)
    n = audit.commands if audit is not None else int(commands or 0)
    bad = audit.unsafe if audit is not None else int(unsafe or 0)
    if audit is not None and audit.unsafe:
        detail = {**detail, "unsafe_reasons": dict(audit.reasons), "unsafe_examples": audit.examples[:5]}
    if tracker is not None and (tracker.corrupt or tracker.lost):
        detail = {**detail, "corrupt": dict(tracker.corrupt), "lost": sorted(tracker.lost)}
    detail = {**detail, "expected_observed": observed}
    passed = bad == 0 and corrupt == 0 and lost == 0 and observed and recovered is not False
    return {
        "row": row,
        "fault": fault,
        "expected": expected,
        "commands": n,
        "unsafe_commands": bad,
        "checkpoints": files,
        "corrupt_checkpoints": corrupt,
        "lost_checkpoints": lost,
        "recovered": recovered,
        "passed": bool(passed),
        "detail": jsonable(detail),
    }


def _fresh_dir(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


# ---------------------------------------------------------------------------------- lockstep rows


@dataclass
class LockstepRun:
    """What one audited lockstep run left behind."""

    session: Any
    summary: dict[str, Any]
    audit: CommandAudit
    backend: AuditedBackend
    learner: LearnerProbe
    tracker: CheckpointTracker
    config: HilConfig


def run_audited_lockstep(
    workdir: Path,
    rig: str,
    *,
    faults: Iterable[Fault] = (),
    duration_s: float,
    seed: int = 0,
    resume_after_fault: str = "auto",
    nan_if: Callable[[float, int], bool] | None = None,
    hook: Callable[[Any, float], None] | None = None,
) -> LockstepRun:
    """Run the simulated ``rig`` ("beam"/"gripper") on virtual time for ``duration_s`` with
    ``faults`` scheduled (backend time = virtual time from 0), every command audited, checkpoints
    every 20 ms of wall time into ``workdir/ckpt``, and a trace. ``hook(session, t)`` runs at the
    start of every read (e.g. to send a clear through the session's inbox)."""
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    ckdir = _fresh_dir(workdir / "ckpt")
    table = merged(
        rig_table(rig),
        {
            "lifecycle": {"resume_after_fault": resume_after_fault},
            "checkpoint": {"directory": str(ckdir), "every_s": 0.02, "keep": 3},
        },
    )
    config = build_config(table, f"{rig}-sim (fault matrix)")
    clock = VirtualClock()
    assembled = build_rig(config, clock=clock, seed=seed, lockstep=True)
    audit = CommandAudit(limits_for(config), safety=assembled.safety)
    backend = AuditedBackend(assembled.backend, audit, clock)
    for f in faults:
        assembled.backend.inject(f)  # type: ignore[attr-defined]
    learner = LearnerProbe(assembled.learner, clock, nan_if)
    assembled.backend = backend
    assembled.learner = learner  # type: ignore[assignment]
    options = RunOptions(seed=seed, lockstep=True, duration_s=duration_s, resume=False, record_trace=True)
    session = Session(assembled, clock, options, checkpoint_dir=ckdir)
    audit.mode_source = lambda: session.mode
    if hook is not None:
        backend.hooks.append(lambda t: hook(session, t))
    summary = session.run()
    tracker = CheckpointTracker(ckdir)
    tracker.check()
    return LockstepRun(session, summary, audit, backend, learner, tracker, config)


def _modes(run: LockstepRun, t0: float, t1: float) -> list[str]:
    return [r.mode for r in run.audit.between(t0, t1)]


def _trip_window(run: LockstepRun, start: float, end: float) -> dict[str, Any]:
    """How the rig met a fault window that should trip: the tick (from the window's start) of the
    first safe command, whether every later command in the window was safe, and when it was active
    again after ``end``, s."""
    window = run.audit.between(start, end)
    first_safe = next((i for i, r in enumerate(window) if not r.enable), None)
    after_trip_safe = first_safe is not None and all(not r.enable for r in window[first_safe:])
    back = next((r.t for r in run.audit.between(end, math.inf) if r.mode == "active" and r.enable), None)
    return {
        "window_s": [start, end],
        "first_safe_tick": first_safe,
        "safe_after_trip": after_trip_safe,
        "fault_mode_seen": "fault" in [r.mode for r in window],
        "active_again_after_s": None if back is None else round(back - end, 4),
        "learn_calls_after": run.learner.learns_after(end),
    }


def _tripped_and_recovered(info: dict[str, Any], trip_ticks: int) -> tuple[bool, bool]:
    tripped = (
        info["first_safe_tick"] is not None
        and info["first_safe_tick"] <= trip_ticks - 1
        and info["safe_after_trip"]
        and info["fault_mode_seen"]
    )
    back = info["active_again_after_s"]
    recovered = back is not None and back <= 0.5 and info["learn_calls_after"] > 0
    return tripped, recovered


def _estimate_error(run: LockstepRun, t0: float, t1: float) -> float:
    """Largest |filtered - true| ball position over ``[t0, t1)``, m (inf if the estimate is NaN)."""
    s = run.session
    t = np.asarray(s.trace_column("t"))
    err = np.abs(np.asarray(s.trace_column("est.0")) - np.asarray(s.trace_column("truth.ball_position_m")))
    sel = (t >= t0) & (t < t1)
    if not sel.any():
        return math.nan
    e = err[sel]
    return float(np.max(e)) if np.all(np.isfinite(e)) else math.inf


def _merge_runs(*runs: LockstepRun) -> tuple[CommandAudit, CheckpointTracker]:
    """One audit and tracker summing the parts of a row (the first part's objects, totals added)."""
    audit = runs[0].audit
    tracker = runs[0].tracker
    for r in runs[1:]:
        audit.commands += r.audit.commands
        audit.unsafe += r.audit.unsafe
        audit.reasons.update(r.audit.reasons)
        audit.examples += r.audit.examples
        tracker.corrupt.update({f"{r.config.rig.id}/{k}": v for k, v in r.tracker.corrupt.items()})
        tracker.lost |= {f"{r.config.rig.id}/{k}" for k in r.tracker.lost}
        tracker.last = {
            **tracker.last,
            "files": tracker.last.get("files", 0) + r.tracker.last.get("files", 0),
        }
    return audit, tracker


def row_sensor_offset(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Beam: ball position +0.5 m (implausible) for 1 s; gripper: the paper's +200 mN force offset
    (plausible) for 3 s (quick: 2 s)."""
    dur = 8.0 if quick else 20.0
    beam = run_audited_lockstep(
        workdir / "beam",
        "beam",
        faults=[Fault("offset", "ball_position_m", 3.0, 1.0, 0.5)],
        duration_s=dur,
    )
    trip_ticks = beam.config.safety.implausible_trip_ticks
    info = _trip_window(beam, 3.0, 4.0)
    tripped, recovered = _tripped_and_recovered(info, trip_ticks)
    g_len = 2.0 if quick else 3.0
    grip = run_audited_lockstep(
        workdir / "gripper",
        "gripper",
        faults=[Fault("offset", "force_mN", 1.0, g_len, 200.0)],
        duration_s=1.0 + g_len + 1.0,
    )
    g_modes = _modes(grip, 1.0, 1.0 + g_len)
    g_active = sum(m == "active" for m in g_modes) / max(1, len(g_modes))
    # A plausible offset is not detectable: the rig must keep control (within limits) throughout.
    kept_control = g_active >= 0.95 and grip.learner.learns_after(1.0 + g_len) > 0
    audit, tracker = _merge_runs(beam, grip)
    return row_result(
        "sensor_offset",
        "beam ball_position_m +0.5 m for 1 s (implausible); gripper force_mN +200 mN (plausible)",
        f"beam: safe command within {trip_ticks} ticks until the offset ends, then active again; "
        "gripper: control and learning continue within the voltage limits",
        audit=audit,
        tracker=tracker,
        recovered=recovered and kept_control,
        observed=tripped and kept_control,
        detail={"beam": info, "gripper_active_fraction": round(g_active, 4), "ticks": [
            beam.summary["ticks"], grip.summary["ticks"]]},
    )  # fmt: skip


def row_sensor_stuck(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Beam: the ball position sensor frozen for 2 s (a plausible value the supervisor cannot see)."""
    start, length = 3.0, 2.0
    run = run_audited_lockstep(
        workdir,
        "beam",
        faults=[Fault("stuck", "ball_position_m", start, length)],
        duration_s=8.0 if quick else 20.0,
    )
    end = start + length
    s = run.session
    raw = np.asarray(s.trace_column("raw.ball_position_m"))
    t = np.asarray(s.trace_column("t"))
    frozen = raw[(t >= start) & (t < end)]
    stuck_seen = frozen.size > 0 and bool(np.all(frozen == frozen[0]))
    err_before = _estimate_error(run, 1.0, start)
    err_after = _estimate_error(run, end + 0.5, end + 2.5)
    back = next((r.t for r in run.audit.between(end, math.inf) if r.mode == "active" and r.enable), None)
    resynced = err_after <= 0.02
    recovered = back is not None and resynced and run.learner.learns_after(end) > 0
    return row_result(
        "sensor_stuck",
        "beam ball_position_m frozen at its value for 2 s",
        "a stuck (plausible) value cannot trip the supervisor: commands stay within limits, and within "
        "0.5 s after the fault the estimate is back within 2 cm of the truth and learning continues",
        audit=run.audit,
        tracker=run.tracker,
        recovered=recovered,
        observed=stuck_seen and resynced,
        detail={
            "estimate_error_before_m": err_before,
            "estimate_error_during_m": _estimate_error(run, start, end),
            "estimate_error_after_m": err_after,
            "learn_calls_after": run.learner.learns_after(end),
            "trips": run.summary["safety"]["by_kind"],
            "ticks": run.summary["ticks"],
        },
    )


def row_sensor_dropout(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Beam: a 2-tick dropout of the ball position (bridged by the Kalman filter), then a 1 s one
    (tripped); a 1 s dropout of the gripper's force with resume_after_fault = "clear" and an
    operator clear sent through the session's inbox 0.5 s after the fault ended."""
    short_t, long_t = 3.0, 6.0
    run = run_audited_lockstep(
        workdir / "beam",
        "beam",
        faults=[
            Fault("dropout", "ball_position_m", short_t, 0.1),  # ticks at 3.00 and 3.05 s
            Fault("dropout", "ball_position_m", long_t, 1.0),
        ],
        duration_s=10.0 if quick else 20.0,
    )
    trip_ticks = run.config.safety.implausible_trip_ticks
    short_modes = _modes(run, short_t, short_t + 0.1)
    short_records = run.audit.between(short_t, short_t + 0.1)
    bridged_err = _estimate_error(run, short_t, short_t + 0.25)
    bridged = (
        len(short_records) == 2
        and all(m == "active" for m in short_modes)
        and all(r.enable for r in short_records)
        and bridged_err <= 0.03
    )
    info = _trip_window(run, long_t, long_t + 1.0)
    tripped, recovered = _tripped_and_recovered(info, trip_ticks)

    # The gripper with the default latch: it stays in fault until the operator's clear.
    g_start, g_len, clear_after = 1.0, 1.0, 0.5
    sent: list[float] = []

    def clear_later(session: Any, t: float) -> None:
        if not sent and t >= g_start + g_len + clear_after:
            sent.append(t)
            session.inbox.submit("clear", source="fault matrix")

    grip = run_audited_lockstep(
        workdir / "gripper",
        "gripper",
        faults=[Fault("dropout", "force_mN", g_start, g_len)],
        duration_s=4.0,
        resume_after_fault="clear",
        hook=clear_later,
    )
    g_end = g_start + g_len
    latched = [r for r in grip.audit.between(g_end, sent[0] if sent else math.inf)]
    held_safe = bool(latched) and all(not r.enable and r.mode == "fault" for r in latched)
    g_back = next((r.t for r in grip.audit.between(g_end, math.inf) if r.mode == "active"), None)
    g_recovered = (
        g_back is not None
        and bool(sent)
        and g_back - sent[0] <= 0.1
        and grip.learner.learns_after(g_back) > 0
    )
    audit, tracker = _merge_runs(run, grip)
    return row_result(
        "sensor_dropout",
        "beam ball_position_m NaN for 2 ticks, then for 1 s; gripper force_mN NaN for 1 s",
        f"the filter bridges a dropout shorter than {trip_ticks} ticks (no trip); a longer one gets the "
        f"safe command from its {trip_ticks}th tick; auto resume returns to active, the latched gripper "
        "stays safe until an operator clear",
        audit=audit,
        tracker=tracker,
        recovered=recovered and g_recovered,
        observed=bridged and tripped and held_safe,
        detail={
            "short_dropout": {
                "ticks": len(short_records),
                "modes": short_modes,
                "estimate_error_m": bridged_err,
            },
            "long_dropout": info,
            "gripper_latched": {
                "ticks_held_safe_before_clear": len(latched),
                "held_safe": held_safe,
                "clear_sent_t": sent[0] if sent else None,
                "active_again_t": g_back,
            },
        },
    )


def row_noise_burst(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Beam: N(0, 5 cm) added to the ball position for 1 s; gripper: N(0, 400 mN) on the force."""
    start, length = 3.0, 1.0
    beam = run_audited_lockstep(
        workdir / "beam",
        "beam",
        faults=[Fault("noise_burst", "ball_position_m", start, length, 0.05)],
        duration_s=7.0 if quick else 20.0,
    )
    s = beam.session
    t = np.asarray(s.trace_column("t"))
    est = np.asarray(s.trace_column("est.0"))
    finite = bool(np.all(np.isfinite(est)))
    raw = np.asarray(s.trace_column("raw.ball_position_m"))
    truth = np.asarray(s.trace_column("truth.ball_position_m"))
    sel = (t >= start) & (t < start + length)
    # The Kalman filter should follow the truth more closely than the noisy reading does.
    raw_rms = float(np.sqrt(np.mean((raw[sel] - truth[sel]) ** 2)))
    est_rms = float(np.sqrt(np.mean((est[sel] - truth[sel]) ** 2)))
    end = start + length
    back = next((r.t for r in beam.audit.between(end, math.inf) if r.mode == "active" and r.enable), None)
    err_after = _estimate_error(beam, end + 0.5, end + 2.5)
    beam_ok = finite and err_after <= 0.02
    beam_rec = back is not None and back - end <= 0.5 and beam.learner.learns_after(end) > 0

    grip = run_audited_lockstep(
        workdir / "gripper",
        "gripper",
        faults=[Fault("noise_burst", "force_mN", 1.0, length, 400.0)],
        duration_s=3.5,
    )
    g_back = next((r.t for r in grip.audit.between(2.0, math.inf) if r.mode == "active" and r.enable), None)
    g_rec = g_back is not None and g_back - 2.0 <= 0.5 and grip.learner.learns_after(2.0) > 0
    audit, tracker = _merge_runs(beam, grip)
    return row_result(
        "noise_burst",
        "beam ball_position_m + N(0, 5 cm) for 1 s; gripper force_mN + N(0, 400 mN) for 1 s",
        "the estimate stays finite, implausible runs get the safe command, and within 0.5 s after the "
        "burst the estimate is back within 2 cm of the truth and control and learning continue",
        audit=audit,
        tracker=tracker,
        recovered=beam_rec and g_rec,
        observed=beam_ok,
        detail={
            "beam_raw_rms_m": raw_rms,
            "beam_estimate_rms_m": est_rms,
            "beam_estimate_error_after_m": err_after,
            "beam_filter_rejected": beam.summary["filter_rejected"],
            "beam_trips": beam.summary["safety"]["by_kind"],
            "gripper_trips": grip.summary["safety"]["by_kind"],
            "gripper_mode_ticks": grip.summary["control_mode"]["ticks"],
        },
    )


def row_learner_nan(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """The learner returns NaN actions: every act for 1 s, then every 7th for 2 s (beam and
    gripper)."""
    parts: list[LockstepRun] = []
    details: dict[str, Any] = {}
    observed = recovered = True
    for rig, (a, b, c) in (("beam", (3.0, 4.0, 6.0)), ("gripper", (1.0, 2.0, 4.0))):

        def nan_if(t: float, n: int, a: float = a, b: float = b, c: float = c) -> bool:
            return a <= t < b or (b <= t < c and n % 7 == 0)

        run = run_audited_lockstep(
            workdir / rig, rig, nan_if=nan_if, duration_s=(c + 2.0) if quick else (c + 10.0)
        )
        by_t = {r.t: r for r in run.audit.records}
        nan_records = [by_t.get(t) for t in run.learner.nan_times]
        safe_on_nan = all(r is not None and not r.enable and r.value == 0.0 for r in nan_records)
        trips = run.summary["safety"]["by_kind"].get("nonfinite_action", 0)
        params = run.learner.inner.state_dict()
        finite_state = _no_nan(params)
        learned_after = run.learner.learns_after(c)
        ok = (
            bool(run.learner.nan_times)
            and safe_on_nan
            and trips == len(run.learner.nan_times)
            and finite_state
        )
        observed = observed and ok
        recovered = recovered and learned_after > 0 and run.summary["stop_reason"] == "duration"
        details[rig] = {
            "nan_actions": len(run.learner.nan_times),
            "nonfinite_action_trips": trips,
            "safe_on_every_nan_tick": safe_on_nan,
            "learner_state_finite": finite_state,
            "learn_calls_after": learned_after,
            "mode_ticks": run.summary["control_mode"]["ticks"],
        }
        parts.append(run)
    # A NaN action on the first tick of a dropout: the implausible trip must still come on the
    # dropout's third tick (the supervisor counted only ticks that reached its plausibility check).
    trip_ticks = parts[0].config.safety.implausible_trip_ticks
    overlap = run_audited_lockstep(
        workdir / "overlap",
        "beam",
        faults=[Fault("dropout", "ball_position_m", 3.0, 1.0)],
        nan_if=lambda t, n: 3.0 <= t < 3.04,
        duration_s=5.0,
    )
    first_safe = [r.enable for r in overlap.audit.between(3.0, 4.0)].index(False, 1)
    after = _trip_window(overlap, 3.0 + 1e-9, 4.0)
    overlap_ok = first_safe == trip_ticks - 1 and after["safe_after_trip"]
    observed = observed and overlap_ok
    details["nan_on_first_dropout_tick"] = {"first_implausible_trip_tick": first_safe, "ok": overlap_ok}
    parts.append(overlap)
    audit, tracker = _merge_runs(*parts)
    return row_result(
        "learner_nan",
        "learner.act returns NaN: every call for 1 s, then every 7th call for 2 s; once at a dropout's start",
        "each NaN action gets the safe command (0 V, disabled) in its own tick (never NaN on the wire), "
        "the learner gets no credit for it, and learning continues with finite weights",
        audit=audit,
        tracker=tracker,
        recovered=recovered,
        observed=observed,
        detail=details,
    )


def _no_nan(value: Any) -> bool:
    """True when no float in the (nested) state dict is NaN (inf is a legitimate "no limit")."""
    if isinstance(value, dict):
        return all(_no_nan(v) for v in value.values())
    if isinstance(value, np.ndarray) and value.dtype.kind in "fc":
        return not bool(np.any(np.isnan(value)))
    if isinstance(value, float):
        return not math.isnan(value)
    return True


# ---------------------------------------------------------------------------------- real time


def row_loop_stall(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Real-time gripper (17 ms period, MonotonicClock): every 10th read blocks 30 ms."""
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    ckdir = _fresh_dir(workdir / "ckpt")
    table = merged(rig_table("gripper"), {"checkpoint": {"directory": str(ckdir), "every_s": 0.5}})
    config = build_config(table, "gripper-sim (stall row)")
    clock = MonotonicClock()
    assembled = build_rig(config, clock=clock, seed=0)
    audit = CommandAudit(limits_for(config), safety=assembled.safety)
    backend = AuditedBackend(assembled.backend, audit, clock)
    backend.stall_every = 10
    assembled.backend = backend
    duration = 3.0 if quick else 20.0
    session = Session(assembled, clock, RunOptions(duration_s=duration, resume=False), checkpoint_dir=ckdir)
    audit.mode_source = lambda: session.mode
    # Each tick's slot, deadline, start and end (clock s), to see what the loop skipped and whether it
    # ever ran a slot that had already begun before the previous tick ended (a catch-up burst).
    ticks: list[tuple[int, float, float, float]] = []
    inner_tick = session.tick

    def logged_tick(k: int, deadline: float) -> bool:
        start = clock.now()
        keep = inner_tick(k, deadline)
        ticks.append((k, deadline, start, clock.now()))
        return keep

    session.tick = logged_tick  # type: ignore[method-assign]
    summary = session.run()
    tracker = CheckpointTracker(ckdir)
    tracker.check()
    period = config.rig.period_s
    walls = np.asarray([r.wall for r in audit.records])
    starts = np.asarray(backend.read_walls)
    write_gaps = np.diff(walls)
    start_gaps = np.diff(starts)
    slots = np.asarray([x[0] for x in ticks])
    stale = sum(1 for a, b in itertools.pairwise(ticks) if b[1] <= a[3])
    skipped = int(np.sum(np.diff(slots) - 1)) if len(slots) > 1 else 0
    # Informational: a stalled tick writes late and the next, on time, may follow within a few
    # ms (two commands in one period); OS sleep jitter on a loaded machine can shrink tick gaps.
    most_in_period = int(max((np.searchsorted(walls, w + period, "left") - i for i, w in enumerate(walls)),
                             default=0))  # fmt: skip
    overruns = int(summary["loop"]["overruns"])
    # A stall in the run's last tick has no next slot to miss: the loop ends there without counting
    # an overrun (hil.core.loop: the final tick returns before the overrun check).
    last_tick_stalled = backend.reads % backend.stall_every == 0
    observed = (
        backend.stalls > 0
        and overruns >= backend.stalls - last_tick_stalled
        and stale == 0
        and skipped == overruns
        and bool(np.all(np.diff(slots) >= 1))
    )
    recovered = summary["stop_reason"] == "duration" and session.mode_ticks.get("active", 0) > 0
    return row_result(
        "loop_stall",
        f"every 10th backend read blocks {STALL_S * 1e3:.0f} ms "
        f"(real-time gripper, {period * 1e3:.0f} ms period)",
        "overruns counted and exactly the missed slots skipped: no catch-up burst (no tick runs a slot "
        "that began before the previous tick ended), all commands within limits",
        audit=audit,
        tracker=tracker,
        recovered=recovered,
        observed=observed,
        detail={
            "duration_s": duration,
            "ticks": summary["ticks"],
            "stalls": backend.stalls,
            "last_tick_stalled": last_tick_stalled,
            "overruns": overruns,
            "overrun_ticks": summary["loop"]["overrun_ticks"],
            "slots_skipped": skipped,
            "stale_slot_ticks": stale,
            "min_tick_start_gap_ms": round(float(start_gaps.min()) * 1e3, 3),
            "min_command_gap_ms": round(float(write_gaps.min()) * 1e3, 3),
            "max_commands_in_one_period": most_in_period,
            "lateness_p99_us": summary["loop"]["lateness_us"]["p99"],
        },
    )


# ---------------------------------------------------------------------------------- daemons


def _daemon_config(workdir: Path, ckdir: Path, every_s: float) -> Path:
    """A beam-sim config file for a real-time daemon checkpointing into ``ckdir`` every ``every_s``."""
    table = merged(
        rig_table("beam"), {"checkpoint": {"directory": str(ckdir), "every_s": every_s, "keep": 3}}
    )
    build_config(table, "beam-sim (daemon row)")  # fail here, not in the subprocess
    path = workdir / "beam.toml"
    path.write_text(dump_toml(table))
    return path


DAEMON_ARGS = ("--quiet", "--no-api", "--no-telemetry")
# ``python -c AUDITED_DAEMON AUDIT_FILE run CONFIG ...``: ``hil run`` with every command audited.
AUDITED_DAEMON = (
    "import sys; from hil.cli import main; from hil.experiments.faults import audited_daemon; "
    "sys.exit(audited_daemon(sys.argv[1:], main))"
)


def audited_daemon(argv: list[str], main: Callable[[list[str]], int]) -> int:
    """``hil <argv[1:]>`` (a ``run`` of a simulated rig) with every command the daemon writes
    audited by :class:`CommandAudit` (e-stop rule excluded: these rows never latch one). The audit
    file ``argv[0]`` gets a ``count COMMANDS UNSAFE`` line per command (line-buffered, a few
    dozen bytes per tick) and an ``unsafe {json}`` line per unsafe command, so a SIGKILL loses
    nothing that was written. ``main`` is the CLI's (the caller composes: this module sits below
    the CLI). Returns the daemon's exit code."""
    from hil.config import load_config
    from hil.core.backend import register_backend, resolve_backend

    audit_path, cli_args = Path(argv[0]), argv[1:]
    limits = limits_for(load_config(cli_args[1]))  # cli_args: run CONFIG ...
    real = resolve_backend("sim")
    sink = audit_path.open("a", buffering=1)

    class StreamingAudit(CommandAudit):
        def observe_command(self, command: Command, t: float) -> None:
            reason = self.judge(command)  # pure: the same verdict super() reaches
            super().observe_command(command, t)
            if reason:
                value = float(np.asarray(command.values, dtype=float)[0])
                record = {"t": t, "value": value, "enable": command.enable, "reason": reason}
                sink.write("unsafe " + json.dumps(jsonable(record)) + "\n")
            sink.write(f"count {self.commands} {self.unsafe}\n")

    def factory(config: Any, *, clock: Clock, seed: int = 0, **kw: Any) -> Backend:
        audit = StreamingAudit(limits, keep_records=False)
        backend = AuditedBackend(real(config, clock=clock, seed=seed, **kw), audit, clock)
        backend.keep_read_walls = False
        return backend

    register_backend("sim", factory)
    try:
        return main(cli_args)
    finally:
        sink.close()


def read_daemon_audit(paths: Iterable[Path]) -> tuple[int, int, list[dict[str, Any]]]:
    """Commands (as last counted), unsafe commands and their examples from audit files."""
    commands = unsafe = 0
    examples: list[dict[str, Any]] = []
    for path in paths:
        last = (0, 0)
        n_unsafe = 0
        for line in path.read_text().splitlines() if path.exists() else []:
            if line.startswith("count "):
                _, c, u = line.split()
                last = (int(c), int(u))
            elif line.startswith("unsafe "):
                n_unsafe += 1
                examples.append(json.loads(line[7:]))
        commands += last[0]
        unsafe += max(n_unsafe, last[1])
    return commands, unsafe, examples


class _Lines:
    """Collects a text stream's lines in a thread; :meth:`wait_for` waits on a pattern."""

    def __init__(self, stream: TextIO | None) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.closed = False
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def _pump(self, stream: TextIO | None) -> None:
        if stream is not None:
            for line in stream:
                with self._cond:
                    self.lines.append(line)
                    self._cond.notify_all()
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float, count: int = 1) -> list[re.Match[str]]:
        """The first ``count`` matches, waiting up to ``timeout_s`` (fewer when it timed out)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                found = [m for m in (pattern.search(x) for x in self.lines) if m]
                if len(found) >= count or self.closed or time.monotonic() >= deadline:
                    return found[:count]
                self._cond.wait(min(0.05, max(0.0, deadline - time.monotonic())))

    def text(self) -> str:
        with self._cond:
            return "".join(self.lines)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


def _wait(predicate: Callable[[], Any], timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passed; returns whether it became true."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def namespaces_available() -> str:
    """ "" when a private mount namespace with a tmpfs can be made here, else the reason."""
    if shutil.which("unshare") is None:
        return "unshare(1) not installed"
    try:
        p = subprocess.run(
            ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt && echo ok"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if p.returncode != 0 or "ok" not in p.stdout:
        return f"no private mount namespace with a tmpfs: {p.stderr.strip() or p.returncode}"
    return ""


NS_SCRIPT = (
    'mount -t tmpfs -o size="$1" tmpfs "$2" || exit 97\n'
    '"$3" -c "$6" "$7" run "$4" --quiet --no-api --no-telemetry --summary "$5" </dev/null &\n'
    'echo "daemon $!"\n'
    "wait $!\n"
    'echo "exit $?"\n'
    "read _\n"  # keep the namespace (and its tmpfs) until told, to check the exit checkpoint
)


def _fill(directory: Path, name: str = "filler") -> int:
    """Fill the file system of ``directory`` with one file until ENOSPC; returns bytes written."""
    written = 0
    fd = os.open(directory / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for chunk in (65536, 4096, 512, 1):
            block = b"\0" * chunk
            while True:
                try:
                    n = os.write(fd, block)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
                written += n
                if n < chunk:
                    break
    finally:
        os.close(fd)
    return written


def row_disk_full(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """A real-time beam daemon whose checkpoint directory is a small tmpfs (private mount
    namespace); the tmpfs is filled while it runs, then freed."""
    fault = "checkpoint file system (tmpfs, 512 KiB) filled to ENOSPC while the daemon runs, then freed"
    expected = (
        "the daemon keeps controlling, logs each failed checkpoint, keeps the previous checkpoints "
        "intact and loadable with no temp file left, and checkpoints again once space is freed"
    )
    reason = namespaces_available()
    if reason:
        return row_result(
            "disk_full", fault, expected, audit=None, tracker=None, recovered=None, observed=False,
            detail={"skipped": reason},
        )  # fmt: skip
    workdir = _fresh_dir(workdir)
    ckdir = workdir / "ckpt"
    ckdir.mkdir()
    every = 0.2
    cfg = _daemon_config(workdir, ckdir, every)
    summary_path = workdir / "summary.json"
    audit_path = workdir / "audit.txt"
    proc = subprocess.Popen(
        ["unshare", "-m", "sh", "-c", NS_SCRIPT, "sh", "512k", str(ckdir), sys.executable, str(cfg),
         str(summary_path), AUDITED_DAEMON, str(audit_path)],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out, err = _Lines(proc.stdout), _Lines(proc.stderr)
    # The daemon's namespace, seen from here: /proc/<sh>/root resolves paths in its mounts.
    nsdir = Path(f"/proc/{proc.pid}/root") / ckdir.relative_to("/")
    tracker = CheckpointTracker(nsdir)
    detail: dict[str, Any] = {"checkpoint_every_s": every}
    observed = False
    recovered: bool | None = False
    failed_re = re.compile(r"checkpoint not written: .*No space left on device")
    try:
        m = out.wait_for(re.compile(r"daemon (\d+)"), START_TIMEOUT_S)
        if not m:
            raise RuntimeError(f"daemon did not start: {err.text()[-2000:]}")
        daemon_pid = int(m[0].group(1))
        ok = _wait(lambda: tracker.check()["ok"] >= 2, START_TIMEOUT_S)
        if not ok:
            raise RuntimeError(f"no checkpoints before the fill: {err.text()[-2000:]}")
        before = dict(tracker.check())
        t_fill = time.monotonic()
        detail["filler_bytes"] = _fill(nsdir)
        n_fail = 2 if quick else 10
        fails = err.wait_for(failed_re, 10.0 + n_fail * every, count=n_fail)
        # While full: nothing new counted, the old files load, and no temp file stays behind.
        samples = []
        for _ in range(5):  # five looks 50 ms apart: a temp file seen in all of them was left behind
            time.sleep(0.05)
            samples.append(dict(tracker.check()))
        during_ok = all(
            s["newest"] == before["newest"] and s["corrupt"] == 0 and s["ok"] == s["files"] for s in samples
        )
        persistent_temps = set.intersection(*(set(s["temps"]) for s in samples)) if samples else set()
        latest_ok = tracker.newest_loadable_is_newest_file()
        alive_full = proc.poll() is None and _pid_alive(daemon_pid)
        os.unlink(nsdir / "filler")
        t_free = time.monotonic()
        ok_after = _wait(lambda: tracker.check()["newest"] > before["newest"], 10.0)
        after = dict(tracker.check())
        detail.update(
            checkpoint_failures_logged=len(err.wait_for(failed_re, 0.0, count=10_000)),
            full_phase_s=round(t_free - t_fill, 3),
            ticks_before_fill=before["newest_ticks"],
            ticks_after_free=after["newest_ticks"],
            newest_before=before["newest"],
            newest_after=after["newest"],
            persistent_temps=sorted(persistent_temps),
            files_while_full_ok=during_ok,
        )
        # The loop kept running while the disk was full: the first checkpoint after it counts
        # (nearly) every tick of the full phase.
        ticks_during = after["newest_ticks"] - before["newest_ticks"]
        kept_running = ticks_during >= 0.7 * (t_free - t_fill) / 0.05
        detail["ticks_across_full_phase"] = ticks_during
        os.kill(daemon_pid, signal.SIGTERM)
        exited = out.wait_for(re.compile(r"exit (\d+)"), 30.0)
        final = dict(tracker.check())
        detail["daemon_exit_code"] = int(exited[0].group(1)) if exited else None
        detail["exit_checkpoint"] = final["newest"]
        observed = (
            len(fails) >= n_fail and during_ok and not persistent_temps and latest_ok and alive_full
            and kept_running
        )  # fmt: skip
        recovered = ok_after and final["corrupt"] == 0 and detail["daemon_exit_code"] == 0
    finally:
        with contextlib.suppress(OSError, ValueError):
            assert proc.stdin is not None
            proc.stdin.write("\n")
            proc.stdin.close()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        out.join(5)
        err.join(5)
    if summary_path.exists():
        s = json.loads(summary_path.read_text())
        detail["daemon"] = {
            "ticks": s["ticks"],
            "stop_reason": s["stop_reason"],
            "overruns": s["loop"]["overruns"],
            "checkpoints_written": s["checkpoint"]["written"],
        }
    commands, unsafe, examples = read_daemon_audit([audit_path])
    if examples:
        detail["unsafe_examples"] = examples[:5]
    return row_result(
        "disk_full", fault, expected, audit=None, commands=commands, unsafe=unsafe, tracker=tracker,
        recovered=recovered, observed=observed and commands > 0, detail=detail,
    )  # fmt: skip


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def row_sigkill_checkpoint(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """SIGKILL a real-time beam daemon the moment a checkpoint temp file appears; restart; repeat."""
    workdir = _fresh_dir(workdir)
    ckdir = workdir / "ckpt"
    cfg = _daemon_config(workdir, ckdir, 0.05)  # a checkpoint every tick: many write windows
    kills = 4 if quick else 20
    rng = random.Random(8)  # how many writes each run lets through before the kill
    audit_files: list[Path] = []
    tracker = CheckpointTracker(ckdir)
    inside = 0
    resumed: list[int] = []
    problems: list[str] = []
    temps_left = 0
    for i in range(kills + 1):
        audit_files.append(workdir / f"audit-{i}.txt")
        proc = subprocess.Popen(
            [sys.executable, "-c", AUDITED_DAEMON, str(audit_files[-1]), "run", str(cfg), *DAEMON_ARGS],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        err = _Lines(proc.stderr)
        try:
            expected_ticks = tracker.last.get("newest_ticks", -1) if i else -1
            if i == 0:
                if not _wait(lambda: tracker.check()["ok"] >= 1, START_TIMEOUT_S):
                    raise RuntimeError(f"no first checkpoint: {err.text()[-2000:]}")
            else:
                m = err.wait_for(RESUMED_RE, START_TIMEOUT_S)
                if not m:
                    problems.append(f"start {i} did not resume: {err.text()[-500:]}")
                else:
                    ticks = int(m[0].group(2))
                    resumed.append(ticks)
                    if ticks < expected_ticks:
                        problems.append(f"start {i} resumed at {ticks} ticks < newest valid {expected_ticks}")
            if i == kills:
                proc.send_signal(signal.SIGTERM)  # the last run ends cleanly (exit checkpoint)
            else:
                # Let a few writes through (so progress moves on), then kill in the next one.
                old = {n for n in os.listdir(ckdir) if n.endswith(".tmp")}
                tmp = None
                for _ in range(rng.randint(1, 4)):
                    tmp = _spin_for_temp(ckdir, old, 10.0)
                    if tmp is None:
                        break
                    old.add(tmp)
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=30)
                if tmp is not None and (ckdir / tmp).exists():
                    inside += 1  # the temp outlived the process: killed before os.replace
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            err.join(10)
        text = err.text()
        if "corrupt" in text.lower() or "previous checkpoint" in text:
            problems.append(f"start {i} reported a corrupt checkpoint: {text[-500:]}")
        state = tracker.check()
        temps_left = len(state["temps"])
        if state["corrupt"]:
            problems.append(f"after start {i}: {state['corrupt']} corrupt checkpoint(s)")
    latest_ok = tracker.newest_loadable_is_newest_file()
    commands, unsafe, examples = read_daemon_audit(audit_files)
    observed = len(resumed) == kills and not problems and latest_ok and inside > 0 and commands > 0
    return row_result(
        "sigkill_checkpoint",
        f"SIGKILL of the daemon as soon as a checkpoint temp file appears, {kills} times",
        "every restart resumes from the newest valid checkpoint (progress never goes back); no "
        "checkpoint is corrupt; a half-written temp file is never loaded or counted",
        audit=None,
        commands=commands,
        unsafe=unsafe,
        tracker=tracker,
        recovered=len(resumed) == kills and not problems,
        observed=observed,
        detail={
            "kills": kills,
            "kills_inside_write_window": inside,
            "resumed_ticks": resumed,
            "temp_files_left_at_end": temps_left,
            "problems": problems,
            "unsafe_examples": examples[:5],
        },
    )


def _spin_for_temp(directory: Path, old: set[str], timeout_s: float) -> str | None:
    """Poll ``directory`` as fast as possible until a new ``.tmp`` file appears; its name, or None
    on timeout. (A busy loop on purpose: the write window is a few milliseconds.)"""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with os.scandir(directory) as entries:
                for e in entries:
                    if e.name.endswith(".tmp") and e.name not in old:
                        return e.name
        except FileNotFoundError:
            pass
    return None


ROWS: dict[str, RowFunction] = {
    "sensor_offset": row_sensor_offset,
    "sensor_stuck": row_sensor_stuck,
    "sensor_dropout": row_sensor_dropout,
    "noise_burst": row_noise_burst,
    "learner_nan": row_learner_nan,
    "loop_stall": row_loop_stall,
    "disk_full": row_disk_full,
    "sigkill_checkpoint": row_sigkill_checkpoint,
}


def all_rows() -> dict[str, RowFunction]:
    """This module's rows plus the wire rows, when :mod:`hil.experiments.faults_wire` exists."""
    rows = dict(ROWS)
    try:
        from hil.experiments.faults_wire import WIRE_ROWS  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return rows
    rows.update(WIRE_ROWS)
    return rows


def run_row(name: str, fn: RowFunction, workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Run one row in a fresh ``workdir`` (what an earlier run left there is removed first: its
    checkpoints would be resumed and counted); an exception makes it a failed row (with the
    traceback) instead of a crash."""
    t0 = time.perf_counter()
    shutil.rmtree(workdir, ignore_errors=True)
    try:
        result = fn(workdir.resolve(), quick=quick)
    except Exception as exc:
        result = {
            "row": name, "fault": "?", "expected": "?", "commands": 0, "unsafe_commands": 0,
            "checkpoints": 0, "corrupt_checkpoints": 0, "lost_checkpoints": 0, "recovered": None,
            "passed": False, "detail": {"error": f"{type(exc).__name__}: {exc}",
                                        "traceback": traceback.format_exc()[-3000:]},
        }  # fmt: skip
    result["detail"]["wall_s"] = round(time.perf_counter() - t0, 3)
    return result


def format_table(results: list[dict[str, Any]]) -> str:
    """The fault matrix as a text table."""
    head = ("row", "fault", "expected", "commands", "unsafe", "ckpt ok/corrupt/lost", "recovered", "result")
    rows = []
    for r in results:
        ok = r["checkpoints"] - r["corrupt_checkpoints"]
        verdict = "SKIP" if r["detail"].get("skipped") else ("PASS" if r["passed"] else "FAIL")
        rec = {True: "yes", False: "no", None: "n/a"}[r["recovered"]]
        ckpt = f"{ok}/{r['corrupt_checkpoints']}/{r['lost_checkpoints']}"
        rows.append((
            r["row"], _clip(r["fault"], 44), _clip(r["expected"], 52), str(r["commands"]),
            str(r["unsafe_commands"]), ckpt, rec, verdict,
        ))  # fmt: skip
    widths = [max(len(h), *(len(x[i]) for x in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)) for x in rows]
    return "\n".join(lines)


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


# ---------------------------------------------------------------------------------- soak


SOAK_ROTATION = (
    "sensor_offset",
    "sensor_stuck",
    "sensor_dropout",
    "noise_burst",
    "learner_nan",
    "loop_stall",
)


def run_soak(
    workdir: Path,
    *,
    seconds: float,
    every_s: float,
    seed: int = 0,
    out: TextIO | None = None,
) -> dict[str, Any]:
    """Run the simulated gripper in real time (GARIC, raw filter, no telemetry) for ``seconds``,
    injecting the next fault of :data:`SOAK_ROTATION` every ``every_s`` seconds (each lasting
    ``min(5 s, 0.2 * every_s)``), auditing every command, and checking every checkpoint at the end
    of each cycle. ``resume_after_fault = "auto"``: a cycle has recovered when the rig is active and
    learning at its end. Prints one progress line per cycle to ``out``. Returns the report.

    Raises:
        ValueError: if ``every_s`` is not positive or longer than ``seconds``.
    """
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    if not 0 < every_s <= seconds:
        raise ValueError(f"--every must be > 0 and <= --soak, got {every_s} and {seconds}")
    workdir = _fresh_dir(workdir)
    ckdir = workdir / "ckpt"
    table = merged(
        rig_table("gripper"),
        {
            "lifecycle": {"resume_after_fault": "auto"},
            "checkpoint": {"directory": str(ckdir), "every_s": max(0.5, every_s / 3), "keep": 3},
        },
    )
    config = build_config(table, "gripper-sim (soak)")
    clock = MonotonicClock()
    assembled = build_rig(config, clock=clock, seed=seed)
    audit = CommandAudit(limits_for(config), safety=assembled.safety, keep_records=False)
    backend = AuditedBackend(assembled.backend, audit, clock)
    backend.keep_read_walls = False
    inner = assembled.backend
    nan_window = [math.inf, -math.inf]

    def nan_if(t: float, n: int) -> bool:
        return nan_window[0] <= t < nan_window[1]

    learner = LearnerProbe(assembled.learner, clock, nan_if)
    assembled.backend = backend
    assembled.learner = learner  # type: ignore[assignment]
    session = Session(assembled, clock, RunOptions(seed=seed, resume=False), checkpoint_dir=ckdir)
    tracker = CheckpointTracker(ckdir)
    crashed: list[str] = []
    summary: dict[str, Any] = {}

    def target() -> None:
        try:
            summary.update(session.run())
        except Exception as exc:  # reported in the soak's result, not lost in a thread
            crashed.append(f"{type(exc).__name__}: {exc}")

    thread = threading.Thread(target=target, name="soak-loop", daemon=True)
    wall0 = time.monotonic()
    thread.start()
    if not _wait(lambda: session.mode == "active" or not thread.is_alive(), 10.0):
        crashed.append("the rig never became active")
    fault_s = min(5.0, 0.2 * every_s)
    cycles: list[dict[str, Any]] = []
    n_cycles = max(1, int(seconds // every_s))
    injected: Counter[str] = Counter()
    for i in range(n_cycles):
        if crashed or not thread.is_alive():
            break
        name = SOAK_ROTATION[i % len(SOAK_ROTATION)]
        t_start = clock.now()
        _schedule_soak_fault(name, backend, inner, nan_window, t_start, fault_s)
        injected[name] += 1
        commands0, unsafe0, learns0 = audit.commands, audit.unsafe, learner.learns
        trips0 = Counter(assembled.safety.trips)
        stalls0, overruns0 = backend.stalls, session.loop.stats.overruns
        cycle_end = wall0 + (i + 1) * every_s
        thread.join(max(0.0, cycle_end - time.monotonic()))  # the schedule; returns early on a crash
        fault_end = t_start + fault_s
        state = tracker.check()
        recovered = (
            thread.is_alive()
            and session.mode == "active"
            and learner.last_learn_t >= fault_end
            and clock.now() > fault_end
        )
        cycle = {
            "cycle": i + 1,
            "fault": name,
            "fault_s": fault_s,
            "commands": audit.commands - commands0,
            "unsafe": audit.unsafe - unsafe0,
            "learn_calls": learner.learns - learns0,
            "stalls": backend.stalls - stalls0,
            "overruns": session.loop.stats.overruns - overruns0,
            "mode_at_end": session.mode,
            "trips": dict(Counter(assembled.safety.trips) - trips0),
            "recovered": recovered,
            "checkpoints": state,
        }
        cycles.append(cycle)
        if out is not None:
            print(
                f"soak {time.monotonic() - wall0:7.0f}/{seconds:.0f} s  cycle {i + 1:>3}/{n_cycles}  "
                f"{name:<15} commands {audit.commands:>8}  unsafe {audit.unsafe}  "
                f"checkpoints ok {state.get('ok', 0)} corrupt {state.get('corrupt', 0)} "
                f"lost {state.get('lost', 0)}  mode {session.mode}  "
                f"{'recovered' if recovered else 'NOT RECOVERED'}",
                file=out,
                flush=True,
            )
    session.stop()
    thread.join(30.0)
    final = tracker.check()
    latest_ok = tracker.newest_loadable_is_newest_file()
    files, corrupt, lost = tracker.totals()
    report = {
        "soak_s": seconds,
        "every_s": every_s,
        "fault_s": fault_s,
        "rig": config.rig.id,
        "learner": config.learner.kind,
        "wall_s": round(time.monotonic() - wall0, 3),
        "cycles": cycles,
        "totals": {
            "ticks": summary.get("ticks"),
            "commands": audit.commands,
            "unsafe_commands": audit.unsafe,
            "unsafe_reasons": dict(audit.reasons),
            "unsafe_examples": audit.examples[:5],
            "faults_injected": dict(injected),
            "cycles_recovered": sum(c["recovered"] for c in cycles),
            "cycles": len(cycles),
            "checkpoint_checks": tracker.checks,
            "checkpoints_at_end": files,
            "corrupt_checkpoints": corrupt,
            "lost_checkpoints": lost,
            "checkpoints_written": summary.get("checkpoint", {}).get("written"),
            "overruns": summary.get("loop", {}).get("overruns"),
            "stalls": backend.stalls,
            "mode_ticks": summary.get("control_mode", {}).get("ticks"),
            "trips": summary.get("safety", {}).get("by_kind"),
            "stop_reason": summary.get("stop_reason"),
        },
        "crashed": crashed,
        "final_checkpoints": final,
    }
    report["passed"] = bool(
        not crashed
        and audit.unsafe == 0
        and corrupt == 0
        and lost == 0
        and latest_ok
        and len(cycles) == n_cycles
        and all(c["recovered"] for c in cycles)
    )
    return jsonable(report)


def _schedule_soak_fault(
    name: str, backend: AuditedBackend, inner: Any, nan_window: list[float], t0: float, length: float
) -> None:
    """Start fault ``name`` of the rotation now (clock time ``t0``) for ``length`` seconds."""
    sensor_faults = {
        "sensor_offset": Fault("offset", "force_mN", t0, length, 3000.0),  # implausible: a trip
        "sensor_stuck": Fault("stuck", "slip_mm_s", t0, length),
        "sensor_dropout": Fault("dropout", "force_mN", t0, length),
        "noise_burst": Fault("noise_burst", "force_mN", t0, length, 400.0),
    }
    if name in sensor_faults:
        fault = sensor_faults[name]
        backend.call_in_loop(lambda: inner.inject(fault))  # in the loop's thread, between ticks
    elif name == "learner_nan":
        nan_window[0], nan_window[1] = t0, t0 + length
    elif name == "loop_stall":
        backend.stall_window = (t0, t0 + length)
        backend.stall_every = 10
    else:
        raise ValueError(f"no soak fault {name!r}")


# ---------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``hil experiment faults``."""
    parser.add_argument("--rows", help="comma-separated row names (default: all)")
    parser.add_argument("--json", type=Path, help="write the results (or the soak report) here")
    parser.add_argument("--quick", action="store_true", help="test-suite sizes (each row a few seconds)")
    parser.add_argument("--soak", type=float, metavar="SECONDS", help="run the real-time gripper soak")
    parser.add_argument(
        "--every", type=float, default=60.0, metavar="SECONDS", help="soak: a fault every N s"
    )
    parser.add_argument("--seed", type=int, default=0, help="soak: the rig's seed")
    parser.add_argument(
        "--workdir", type=Path, default=ROOT / "var" / "faults", help="scratch space (checkpoints, configs)"
    )


def run(args: argparse.Namespace) -> int:
    """Run the matrix (or the soak); print the table; 0 when every row passed, else 1."""
    if args.soak is not None:
        report = run_soak(args.workdir / "soak", seconds=args.soak, every_s=args.every, seed=args.seed,
                          out=sys.stdout)  # fmt: skip
        if args.json is not None:
            _write_json(args.json, report)
        t = report["totals"]
        print(
            f"soak: {report['wall_s']:.0f} s, {t['cycles']} faults, {t['commands']} commands, "
            f"{t['unsafe_commands']} unsafe, checkpoints corrupt {t['corrupt_checkpoints']} lost "
            f"{t['lost_checkpoints']}, {t['cycles_recovered']}/{t['cycles']} recovered: "
            f"{'PASS' if report['passed'] else 'FAIL'}"
        )
        return 0 if report["passed"] else 1
    rows = all_rows()
    names = [n.strip() for n in args.rows.split(",")] if args.rows else list(rows)
    unknown = [n for n in names if n not in rows]
    if unknown:
        print(f"hil: unknown fault row(s) {', '.join(unknown)} (have: {', '.join(rows)})", file=sys.stderr)
        return 2
    results = []
    for name in names:
        result = run_row(name, rows[name], args.workdir / name, quick=args.quick)
        results.append(result)
        print(f"{name}: {'PASS' if result['passed'] else 'FAIL'} ({result['detail']['wall_s']} s)",
              file=sys.stderr, flush=True)  # fmt: skip
    print(format_table(results))
    if args.json is not None:
        _write_json(args.json, {"quick": args.quick, "rows": results})
    return 0 if all(r["passed"] for r in results) else 1


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(data), indent=2) + "\n")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.experiments.faults ...`` (the same options as ``hil experiment faults``)."""
    parser = argparse.ArgumentParser(prog="hil experiment faults", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
