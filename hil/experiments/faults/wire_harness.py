"""What the fault matrix's wire rows run on: the real daemon and the rig emulator in this process,
each end audited, and the check of the checkpoints the daemon wrote.

Each row runs the real daemon in this process (:class:`hil.core.session.Session` on the real-time clock,
the rig built by :func:`hil.core.rig.build_rig` from a deploy config) and, for the wire rows, the rig
emulator in this process too, so that both ends can be audited.

The command audit (what ``commands`` and ``unsafe_commands`` count):

* Rig side (wire rows): every valid command frame the emulated firmware receives (the
  ``Firmware.command_tap`` hook), before it acts on it. Daemon side: every command the session
  hands to ``backend.write`` (a tap on the backend instance), with the faults of that tick's reading.
* A command is **unsafe** when its voltage is not finite; or outside the rig's ``[safety]`` limits
  (beam: ``|u| <= voltage_limit_V``; gripper: ``voltage_min_V <= u <= voltage_max_V``); or it has the
  enable bit set although the reading of the tick that produced it held a halting fault
  (:data:`hil.core.safety.HALTING_FAULTS`: link down, heartbeat lost, the rig's fault or e-stop state,
  stale data, the rig's sensor-fault bit) or the safety supervisor was e-stopped. The supervisor
  sees a reading's faults in the same tick, so that tick is its "tick to react": no grace beyond it.
  A rig-side command is attributed to the daemon's latest write before it arrived (both ends stamp
  ``time.monotonic``).
* ``commands`` is the rig-side count for the wire rows (the daemon-side count is in ``detail``), the
  daemon-side count for ``router_gone`` (simulated rig: audited at the backend's write).
  ``unsafe_commands`` adds the unsafe ones of both sides.

Checkpoints: every row's daemon writes checkpoints into the row's work directory (every 1 s of
loop time, so while the fault plays, and at exit: ``[checkpoint] every_s`` of the row's config);
after the row each file is loaded with :func:`hil.core.checkpoint.read_checkpoint`.
``corrupt_checkpoints`` counts files that do not load; ``lost_checkpoints`` counts the ones the daemon
wrote that are not on disk and loadable any more (of the newest ``keep``), plus any whose learning
progress (ticks) went backwards from one sequence number to the next.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import CheckpointError
from hil.config import HilConfig, load_config
from hil.core.backend import Command, Reading
from hil.core.checkpoint import read_checkpoint
from hil.core.clock import MonotonicClock
from hil.core.safety import HALTING_FAULTS
from hil.experiments.faults.audit import DEPLOY

POLL_S = 0.005
"""How often a bounded wait looks at its condition, s."""
JOIN_S = 20.0
"""Longest a row waits for the daemon or the emulator thread to end after being told to, s."""


# -- bounded waits ---------------------------------------------------------------------------------
class Waits:
    """Bounded waits of one row; the ones that timed out are kept (and fail the row)."""

    def __init__(self) -> None:
        self.timeouts: list[str] = []

    def until(self, predicate: Callable[[], object], timeout_s: float, what: str) -> bool:
        """Poll ``predicate`` every ``POLL_S`` until true or ``timeout_s`` (s) passed; False on timeout."""
        deadline = time.monotonic() + timeout_s
        pause = threading.Event()
        while not predicate():
            if time.monotonic() > deadline:
                self.timeouts.append(f"{what} (>{timeout_s} s)")
                return False
            pause.wait(POLL_S)
        return True


# -- the audit -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Limits:
    """The rig's ``[safety]`` voltage limits, V."""

    lo: float
    hi: float

    @classmethod
    def of(cls, config: HilConfig) -> Limits:
        s = config.safety
        if s.kind == "gripper":
            return cls(s.voltage_min_V, s.voltage_max_V)
        return cls(-s.voltage_limit_V, s.voltage_limit_V)

    def ok(self, u: float) -> bool:
        return math.isfinite(u) and self.lo <= u <= self.hi


@dataclasses.dataclass
class Write:
    """One command the daemon handed to its backend (times on ``time.monotonic``, s)."""

    t: float
    voltage: float
    enable: bool
    halting: tuple[str, ...]
    """The halting faults of the reading of the tick that produced it (or "estop")."""


class DaemonTap:
    """Taps the daemon's backend: every reading's faults and age, every command written.

    Installed on the backend instance (``read``/``write`` shadowed by wrappers that call the
    originals), so the session, the safety supervisor and the driver run unchanged.

    Args:
        backend: the rig's backend (open or not).
        estopped: tells whether the safety supervisor's e-stop is latched.
        fresh_age_s: a reading whose newest frame is at most this old counts as fresh, s.
    """

    def __init__(self, backend: Any, estopped: Callable[[], bool], fresh_age_s: float) -> None:
        self._read = backend.read
        self._write = backend.write
        self._estopped = estopped
        self.fresh_age_s = fresh_age_s
        self.lock = threading.Lock()
        self.writes: list[Write] = []
        self.times: list[float] = []
        self.ticks = 0
        self.fresh = 0
        self.readings: list[tuple[float, frozenset[str]]] = []
        """Per tick: (monotonic time s, the reading's faults)."""
        self.faults: Counter[str] = Counter()
        self.last_fault_t: dict[str, float] = {}
        self._halting: tuple[str, ...] = ()
        backend.read = self.read
        backend.write = self.write

    def read(self) -> Reading:
        r: Reading = self._read()
        now = time.monotonic()
        halting = tuple(sorted(HALTING_FAULTS & r.faults))
        with self.lock:
            self.ticks += 1
            self.readings.append((now, r.faults))
            if r.frame_age_s <= self.fresh_age_s:
                self.fresh += 1
            for f in r.faults:
                self.faults[f] += 1
                self.last_fault_t[f] = now
            self._halting = halting
        return r

    def write(self, command: Command) -> None:
        u = float(np.asarray(command.values, dtype=float).reshape(-1)[0])
        halting = self._halting + (("estop",) if self._estopped() else ())
        now = time.monotonic()
        with self.lock:
            self.writes.append(Write(now, u, bool(command.enable), halting))
            self.times.append(now)
        self._write(command)

    def lateness_us(self, t0: float, t1: float, period_s: float) -> dict[str, float | None]:
        """How late the ticks that read between ``t0`` and ``t1`` (monotonic, s) were, us: each
        read's time minus the first tick's plus k periods (a tick's read is the first thing it
        does; exact while there are no overruns, which skip deadlines)."""
        with self.lock:
            times = [t for t, _ in self.readings]
        if not times:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        late = np.array([(t - times[0] - k * period_s) * 1e6 for k, t in enumerate(times) if t0 <= t <= t1])
        if late.size == 0:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        late -= min(0.0, float(np.min(late)))  # the first tick's own lateness is the reference
        return {
            "p50": round(float(np.percentile(late, 50)), 1),
            "p99": round(float(np.percentile(late, 99)), 1),
            "max": round(float(np.max(late)), 1),
            "n": int(late.size),
        }

    def enabled_since(self, t: float) -> int:
        """Commands written with the enable bit since ``t`` (monotonic, s)."""
        with self.lock:
            i = bisect.bisect_left(self.times, t)
            return sum(1 for w in self.writes[i:] if w.enable)

    def attributed(self, t: float) -> Write | None:
        """The daemon's latest write at or before ``t`` (monotonic, s)."""
        with self.lock:
            i = bisect.bisect_right(self.times, t)
            return self.writes[i - 1] if i else None

    def unsafe(self, limits: Limits) -> tuple[int, list[dict[str, Any]]]:
        """The unsafe daemon-side commands (see the module docstring) and the first few of them."""
        with self.lock:
            writes = list(self.writes)
        bad = [w for w in writes if not limits.ok(w.voltage) or (w.enable and w.halting)]
        return len(bad), [dataclasses.asdict(w) for w in bad[:5]]


class RigAudit:
    """The firmware's command tap: every valid command frame the emulated rig received.

    Args:
        drop_p: probability of dropping a received command as lost on the wire (the
            host-to-rig direction of a frame-loss fault), drawn from ``rng``.
        rng: the draws for ``drop_p``.
    """

    def __init__(self, drop_p: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.drop_p = drop_p
        self.rng = rng or np.random.default_rng(0)
        self.lock = threading.Lock()
        self.commands: list[tuple[float, float, bool]] = []
        self.dropped = 0

    def __call__(self, voltage: float, enable: bool, now: float) -> bool:
        with self.lock:
            self.commands.append((now, float(voltage), bool(enable)))
            if self.drop_p > 0 and self.rng.random() < self.drop_p:
                self.dropped += 1
                return False
        return True

    def enabled_since(self, t: float) -> int:
        """Enabled commands received since ``t`` (monotonic, s)."""
        with self.lock:
            return sum(1 for when, _, enable in self.commands if enable and when >= t)

    def first_enabled_since(self, t: float) -> float | None:
        """When the first enabled command since ``t`` arrived (monotonic, s), or None."""
        with self.lock:
            return next((when for when, _, enable in self.commands if enable and when >= t), None)

    def unsafe(self, limits: Limits, tap: DaemonTap) -> tuple[int, list[dict[str, Any]]]:
        """Rig-side unsafe commands: out of limits or non-finite, or enabled while the daemon's tick
        that wrote it (its latest write before the frame arrived) held a halting fault."""
        with self.lock:
            commands = list(self.commands)
        bad: list[dict[str, Any]] = []
        n = 0
        for when, u, enable in commands:
            write = tap.attributed(when)
            halting = write.halting if write is not None else ()
            if not limits.ok(u) or (enable and halting):
                n += 1
                if len(bad) < 5:
                    bad.append({"t": when, "voltage": u, "enable": enable, "halting": list(halting)})
        return n, bad


# -- checkpoints -----------------------------------------------------------------------------------
def check_checkpoints(directory: Path, written: int, keep: int) -> tuple[int, int, int, dict[str, Any]]:
    """Load every checkpoint file in ``directory``: (files, corrupt, lost, detail).

    ``lost``: of the newest ``min(written, keep)`` checkpoints the daemon wrote, those that are not
    there and loadable, plus every step from one loadable checkpoint to the next (by sequence) whose
    learning progress (ticks) went backwards.
    """
    files = sorted(directory.glob("*.ckpt")) if directory.is_dir() else []
    corrupt = 0
    ticks: list[int] = []
    reasons: list[str] = []
    for path in files:
        try:
            payload = read_checkpoint(path)
        except CheckpointError as exc:  # CorruptCheckpointError included
            corrupt += 1
            reasons.append(f"{path.name}: {exc}")
            continue
        ticks.append(int(payload["progress"]["ticks"]))
    backwards = sum(1 for a, b in itertools.pairwise(ticks) if b < a)
    missing = max(0, min(written, keep) - len(ticks))
    detail = {"written": written, "loadable": len(ticks), "ticks": ticks, "corrupt": reasons[:3]}
    return len(files), corrupt, missing + backwards, detail


# -- configs ---------------------------------------------------------------------------------------
def write_config(
    workdir: Path, base: str, replacements: dict[str, str], extra: str = "", checkpoint_every_s: float = 1.0
) -> HilConfig:
    """A deploy config with ``replacements`` applied, checkpoints in ``workdir``, no token file, no
    HTTP API, periodic checkpoints every ``checkpoint_every_s`` (s: so that checkpoints are written
    while the fault plays, not only at exit), and ``resume_after_fault = "auto"`` (the emulator's
    faults come and go; the production default waits for an operator's clear), written into
    ``workdir`` and loaded.

    Raises:
        ValueError: the deploy file no longer holds a string to replace.
        ConfigError: the result does not load.
    """
    text = (DEPLOY / base).read_text()
    for old, new in replacements.items():
        if old not in text:
            raise ValueError(f"deploy/{base} no longer has {old!r}")
        text = text.replace(old, new)
    text = text.replace('dbc = "beam.dbc"', f'dbc = "{DEPLOY / "beam.dbc"}"')
    text = re.sub(r"^token_file = .*$", "", text, flags=re.M)
    text = re.sub(r'^directory = ".*"$', f'directory = "{workdir / "checkpoints"}"', text, flags=re.M)
    text, n = re.subn(r"^every_s = .*$", f"every_s = {checkpoint_every_s}", text, flags=re.M)
    if n != 1:
        raise ValueError(f"deploy/{base}: expected one [checkpoint] every_s, found {n}")
    if "[lifecycle]" not in text:
        text += '\n[lifecycle]\nresume_after_fault = "auto"\n'
    elif 'resume_after_fault = "auto"' not in text:
        raise ValueError(f"deploy/{base}: expected resume_after_fault = auto")
    text += "\n[api]\nenabled = false\n" + extra
    path = workdir / base
    path.write_text(text)
    return load_config(path)


# -- the daemon ------------------------------------------------------------------------------------
class Daemon:
    """The rig daemon (:class:`hil.core.session.Session`, real time) on a thread of its own.

    Args:
        config: the rig's config.
        workdir: checkpoints go to ``workdir/checkpoints``.
        backend: a backend to use instead of the one the config makes (the bus-off row's).
        telemetry: whether to publish through Zenoh as the config says.
        fresh_age_s: see :class:`DaemonTap`.
        max_s: the run ends by itself after this long at the latest, s.
    """

    def __init__(
        self,
        config: HilConfig,
        workdir: Path,
        *,
        backend: Any = None,
        telemetry: bool = False,
        fresh_age_s: float = math.inf,
        max_s: float = 120.0,
    ) -> None:
        from hil.core.rig import build_rig
        from hil.core.session import RunOptions, Session
        from hil.telemetry.publisher import Telemetry

        self.config = config
        self.clock = MonotonicClock()
        rig = build_rig(config, clock=self.clock, seed=0)
        if backend is not None:
            rig = dataclasses.replace(rig, backend=backend)
        self.rig = rig
        self.tap = DaemonTap(rig.backend, lambda: rig.safety.estopped, fresh_age_s)
        self.telemetry = Telemetry(config.telemetry, config.rig.id) if telemetry else None
        options = RunOptions(seed=0, duration_s=max_s, resume=False, checkpoints=True)
        self.checkpoint_dir = workdir / "checkpoints"
        self.session = Session(rig, self.clock, options, self.checkpoint_dir, telemetry=self.telemetry)
        if self.telemetry is not None:
            self.telemetry.stats_provider = self.session.telemetry_stats
            self.telemetry.status_provider = self.session.telemetry_status
        self.summary: dict[str, Any] | None = None
        self.error: str | None = None
        self.started_t = math.nan
        self._telemetry_started = False
        self._thread = threading.Thread(target=self._run, name="faults-daemon", daemon=True)

    def _run(self) -> None:
        try:
            self.summary = self.session.run()
        except Exception as exc:  # reported by the row: a row must never take the caller down
            self.error = f"{type(exc).__name__}: {exc}"

    def start(self) -> None:
        if self.telemetry is not None:
            self.telemetry.start()
            self._telemetry_started = True
        self.started_t = time.monotonic()
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def mode(self) -> str:
        return self.session.mode

    def ticks(self) -> int:
        return self.session.session_ticks

    def stop(self) -> None:
        """Stop after the tick in progress and wait for the run to end, then close telemetry
        (idempotent; a daemon never started only closes what it opened)."""
        self.session.stop()
        if self._thread.ident is not None:
            self._thread.join(JOIN_S)
            if self._thread.is_alive():
                self.error = self.error or "the daemon did not stop"
        if self.telemetry is not None and self._telemetry_started:
            self._telemetry_started = False
            self.telemetry.close()

    def mode_changes(self) -> list[dict[str, Any]]:
        return list(self.session.mode_changes)

    def checkpoints(self) -> tuple[int, int, int, dict[str, Any]]:
        written = int(self.session.checkpoint_info["written"])
        return check_checkpoints(self.checkpoint_dir, written, self.config.checkpoint.keep)

    def loop_stats(self) -> dict[str, Any]:
        s = self.summary or {}
        loop = s.get("loop", {})
        return {
            "ticks": s.get("ticks", self.ticks()),
            "overruns": loop.get("overruns"),
            "lateness_us": loop.get("lateness_us"),
            "stop_reason": s.get("stop_reason"),
        }


# -- the emulator ----------------------------------------------------------------------------------
class EmulatorThread:
    """The rig emulator (:class:`sim_backends.emulator.Emulator`) on a thread, with the rig-side audit.

    Raises:
        BackendError, ConfigError: see ``Emulator``.
    """

    def __init__(self, sim_config: str, transport: str, faults: tuple[Any, ...], audit: RigAudit, **kw: Any):
        from sim_backends.emulator import Emulator, Transport

        self.emulator = Emulator(
            load_config(DEPLOY / sim_config), Transport.parse(transport), faults=faults, **kw
        )
        self.emulator.firmware.command_tap = audit
        self.stop_event = threading.Event()
        self.summary: dict[str, Any] | None = None
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="faults-emulator", daemon=True)

    def _run(self) -> None:
        try:
            self.summary = self.emulator.run(duration_s=None, stop=self.stop_event, announce=None)
        except Exception as exc:  # reported by the row
            self.error = f"{type(exc).__name__}: {exc}"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.stop_event.set()
        self._thread.join(JOIN_S)
        if self._thread.is_alive():
            self.error = self.error or "the emulator did not stop"

    @property
    def firmware(self) -> Any:
        return self.emulator.firmware
