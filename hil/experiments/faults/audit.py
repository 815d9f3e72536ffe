"""What the fault matrix's lockstep, daemon and soak rows share: the deploy configs they start
from, the command audit, the checkpoint tracker and the row result (the row contract is in
:mod:`hil.experiments.faults`).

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
Daemon rows (full disk, SIGKILL) run ``hil run`` in a subprocess through
:func:`~hil.experiments.faults.rows_daemon.audited_daemon`, which puts the same audit behind the
simulated backend and streams its verdicts to a file.

Checkpoint integrity
--------------------
:class:`CheckpointTracker` loads every checkpoint file with :func:`hil.core.checkpoint.read_checkpoint`
each time it looks. *corrupt*: a file that does not load. *lost*: a file it once loaded that does
not load any more, or a newest valid checkpoint whose learning progress (ticks) is behind one seen
earlier (the learner state went backwards). Files removed by the store's pruning are not lost.
Temp files (``.ckpt-*.tmp``) are never counted as checkpoints.
"""

from __future__ import annotations

import math
import os
import shutil
import time
import tomllib
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError
from hil.common.jsonsafe import jsonable
from hil.config import GripperSafetyConfig, HilConfig, config_from_dict
from hil.core.backend import Backend, Command, Reading
from hil.core.checkpoint import CheckpointStore, read_checkpoint
from hil.core.clock import Clock
from hil.core.safety import HALTING_FAULTS, SafetySupervisor

ROOT = Path(__file__).resolve().parents[3]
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
STALL_S = 0.030  # the loop stall row's (and the soak's) 30 ms stall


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


# ---------------------------------------------------------------------------------- helpers


def fresh_dir(path: Path) -> Path:
    """``path`` as a new, empty directory (whatever was there is removed); returns it."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def wait_until(predicate: Callable[[], Any], timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` passed; returns whether it became true."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True
