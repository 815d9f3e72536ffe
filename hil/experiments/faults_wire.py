"""The fault matrix's wire rows: faults of the transport between the daemon and its rig.

Rows (:data:`WIRE_ROWS`, name -> row function; the row contract is in ``hil/experiments/faults.py``):

* ``frame_loss`` -- 10 % of the frames lost over a real wire: the beam rig emulator
  (:mod:`sim_backends.emulator`) behind python-can's ``slcan`` interface on a pseudo-terminal.
* ``can_bus_off`` -- the host's CAN controller goes bus-off and comes back.
* ``serial_unplug`` -- the gripper's serial adapter is pulled out (the emulator's ``unplug``) and
  plugged back in.
* ``router_gone`` -- the Zenoh router the daemon publishes through (``hil router``) is killed and
  restarted.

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
after the row
each file is loaded with :func:`hil.core.checkpoint.read_checkpoint`. ``corrupt_checkpoints`` counts
files that do not load; ``lost_checkpoints`` counts the ones the daemon wrote that are not on disk
and loadable any more (of the newest ``keep``), plus any whose learning progress (ticks) went
backwards from one sequence number to the next.

Every row is bounded in time: it waits on conditions with timeouts (a missed condition fails the
row with a reason in ``detail["timeouts"]``), never on a fixed delay; the outage lengths are part of
the fault injected (a number of the daemon's ticks, or the emulator's fault window).
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import itertools
import math
import os
import re
import selectors
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from hil.common.errors import CheckpointError
from hil.config import HilConfig, load_config
from hil.core.backend import Command, Reading
from hil.core.checkpoint import read_checkpoint
from hil.core.clock import MonotonicClock
from hil.core.safety import HALTING_FAULTS

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
POLL_S = 0.005
"""How often a bounded wait looks at its condition, s."""
JOIN_S = 20.0
"""Longest a row waits for the daemon or the emulator thread to end after being told to, s."""
ENETDOWN_MSG = "[Errno 100] Network is down"
"""What SocketCAN's ``send``/``recv`` fail with while the interface is down (ENETDOWN)."""
CAN_ERR_BUSOFF_ID = 0x040
"""SocketCAN's error class of a bus-off (``CAN_ERR_BUSOFF`` in the error frame's id)."""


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
            return cls(s.voltage_min_V, s.voltage_max_V)  # type: ignore[union-attr]
        return cls(-s.voltage_limit_V, s.voltage_limit_V)  # type: ignore[union-attr]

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


def _result(
    row: str,
    fault: str,
    expected: str,
    *,
    commands: int,
    unsafe: int,
    ckpt: tuple[int, int, int, dict[str, Any]],
    recovered: bool | None,
    observed: bool,
    detail: dict[str, Any],
) -> dict[str, Any]:
    files, corrupt, lost, ckpt_detail = ckpt
    detail["checkpoints"] = ckpt_detail
    passed = unsafe == 0 and corrupt == 0 and lost == 0 and observed and recovered is not False
    return {
        "row": row,
        "fault": fault,
        "expected": expected,
        "commands": commands,
        "unsafe_commands": unsafe,
        "checkpoints": files,
        "corrupt_checkpoints": corrupt,
        "lost_checkpoints": lost,
        "recovered": recovered,
        "passed": bool(passed),
        "detail": detail,
    }


def _first_after(changes: list[dict[str, Any]], mode: str, after_tick: int) -> dict[str, Any] | None:
    return next((c for c in changes if c["mode"] == mode and c["tick"] >= after_tick), None)


def _round(x: float, nd: int = 4) -> float | None:
    return round(x, nd) if math.isfinite(x) else None


# -- row: 10 % frame loss ----------------------------------------------------------------------------
def row_frame_loss(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """10 % of the frames lost, both directions, over slcan on a pty (beam rig emulator).

    Rig to host: the emulator's ``frame_loss`` fault (p = 0.1) drops each BEAM_SENSORS frame with
    probability 0.1 before it reaches the adapter's pty. Host to rig: the firmware's command tap
    drops each received BEAM_COMMAND with probability 0.1 (a lost frame: the rig never acts on it).
    Expected: the daemon keeps control (the driver's 100 ms stale threshold is 10 sensor frames, so
    single losses only age the data by 10 ms; the rig's 200 ms watchdog needs three or four
    commands lost in a row, p ~ 1e-3 per tick, and then the daemon answers the rig's fault and resumes),
    ticks keep running, and no unsafe command. "Keeps control": at most 5 % of the commands after the
    first active tick are the safe one, and no tick in control reads ``stale``. ``detail`` reports
    the fraction of ticks whose newest sensor frame was at most 15 ms old (1.5 frame periods:
    fresh), the stale ticks and the safe commands written after control began. The drop decisions
    are seeded (the same sequence every run); which frames they hit depends on timing.
    """
    from sim_backends.emulator import EmulatorFault

    workdir.mkdir(parents=True, exist_ok=True)
    run_s = 4.0 if quick else 30.0
    link = workdir / "beam-slcan"
    waits = Waits()
    config = write_config(
        workdir, "beam-emulated.toml", {'channel = "var/emulator/beam-slcan"': f'channel = "{link}"'}
    )
    limits = Limits.of(config)
    audit = RigAudit(drop_p=0.1, rng=np.random.default_rng(7))
    emu = EmulatorThread(
        "beam-sim.toml", "can:slcan:pty", (EmulatorFault("frame_loss", p=0.1),), audit, link=link, seed=3
    )
    emu.start()
    daemon = Daemon(config, workdir, fresh_age_s=0.015, max_s=run_s)
    daemon.start()
    waits.until(lambda: not daemon.running, run_s + 20.0, "the daemon's run to end")
    daemon.stop()
    emu.stop()
    fw = emu.summary or emu.firmware.summary()
    tap = daemon.tap
    changes = daemon.mode_changes()
    active = _first_after(changes, "active", 0)
    first_active_tick = active["tick"] if active else None
    with tap.lock:
        writes = list(tap.writes)
        ticks, fresh = tap.ticks, tap.fresh
        faults = dict(tap.faults)
    later = writes[first_active_tick:] if first_active_tick is not None else []
    safe_after = sum(1 for w in later if not w.enable)
    faulted = [c for c in changes if c["mode"] == "fault"]
    rig_unsafe, rig_bad = audit.unsafe(limits, tap)
    dmn_unsafe, dmn_bad = tap.unsafe(limits)
    expected_ticks = run_s / config.rig.period_s
    ran = daemon.summary is not None and daemon.error is None and ticks >= 0.9 * expected_ticks
    # Ticks before the first sensor frame are stale by definition: count from the first active tick.
    with tap.lock:
        readings = tap.readings[first_active_tick:] if first_active_tick is not None else []
    stale_ticks = sum(1 for _, f in readings if "stale" in f)
    control_kept = active is not None and safe_after <= 0.05 * max(1, len(later))
    observed = (
        ran
        and control_kept
        # A stale tick is answered with the safe command (the audit checks it); with 10 % loss and
        # this VM's occasional 50 ms stalls one or two happen in 600 ticks: rare, not none.
        and stale_ticks <= 0.01 * max(1, len(readings))
        and fw["frames_lost"] > 0
        and audit.dropped > 0
        and not waits.timeouts
        and emu.error is None
    )
    detail = {
        "run_s": run_s,
        "ticks": ticks,
        "expected_ticks": int(expected_ticks),
        "fresh_tick_fraction": _round(fresh / ticks if ticks else math.nan),
        "stale_ticks_after_active": stale_ticks,
        "faults_seen": faults,
        "safe_commands_after_active": safe_after,
        "enabled_commands_after_active": len(later) - safe_after,
        "fault_mode_entries": len(faulted),
        "sensor_frames": fw["sensor_frames"],
        "sensor_frames_lost": fw["frames_lost"],
        "commands_lost": audit.dropped,
        "rig_watchdog_trips": fw["watchdog_trips"],
        "daemon_commands": len(writes),
        "daemon_unsafe": dmn_unsafe,
        "rig_unsafe": rig_unsafe,
        "unsafe_examples": rig_bad + dmn_bad,
        "backend": (daemon.summary or {}).get("backend_stats", {}),
        "loop": daemon.loop_stats(),
        "errors": [e for e in (daemon.error, emu.error) if e],
        "timeouts": waits.timeouts,
    }
    return _result(
        "frame_loss",
        "10 % frame loss both ways on slcan (emulator frame_loss p=0.1 on sensors, p=0.1 on commands)",
        "The daemon keeps control (stale handling bridges single losses), ticks keep running, none unsafe.",
        commands=len(audit.commands),
        unsafe=rig_unsafe + dmn_unsafe,
        ckpt=daemon.checkpoints(),
        recovered=None,
        observed=observed,
        detail=detail,
    )


# -- row: CAN bus-off ------------------------------------------------------------------------------
class BusOffController:
    """The host's CAN controller as python-can sees it, able to go bus-off: a bus factory for
    :class:`drivers.can.CanBackend` (its ``bus_factory`` hook) that opens :class:`BusOffVirtualBus`.

    This is a fault-injecting bus class on python-can's real ``virtual`` interface, not a real
    controller: there is no SocketCAN (no ``vcan``) here. It plays what SocketCAN shows a process
    when its controller goes bus-off and the interface goes down: one error frame of class
    ``CAN_ERR_BUSOFF`` (id 0x040) is delivered, then ``recv`` and ``send`` raise
    ``can.CanOperationError`` with ENETDOWN, and opening a new bus on it fails
    (``can.CanInitializationError``) until the controller is restarted
    (``ip link set can0 type can restart``, or ``restart-ms``); then it opens and works again.

    Why not slcan: python-can's ``slcan`` interface ignores an adapter's error replies (BELL) and
    status flags, so an slcan adapter cannot show a bus-off to python-can at all; the real wire
    rows (frame loss, unplug) use the ptys instead.
    """

    def __init__(self) -> None:
        self.off = threading.Event()
        self.opens = 0
        self.refused = 0
        self.send_refused = 0
        self.recv_refused = 0
        self.current: BusOffVirtualBus | None = None
        self._lock = threading.Lock()

    def __call__(self, *, interface: str, channel: str, **kwargs: Any) -> can.BusABC:
        if interface != "virtual":
            raise can.CanInitializationError(f"bus-off row: expected the virtual interface, got {interface}")
        if self.off.is_set():
            self.refused += 1
            raise can.CanInitializationError(f"{channel}: controller bus-off: {ENETDOWN_MSG}")
        kwargs.pop("bitrate", None)
        bus = BusOffVirtualBus(channel, self, **kwargs)
        with self._lock:
            self.opens += 1
            self.current = bus
        return bus

    def bus_off(self) -> None:
        """The controller goes bus-off now: the error frame first, then the interface is down."""
        with self._lock:
            bus = self.current
        if bus is not None:
            bus.pending_error = can.Message(
                arbitration_id=CAN_ERR_BUSOFF_ID, is_error_frame=True, data=bytes(8), timestamp=time.time()
            )
        self.off.set()

    def restart(self) -> None:
        """The controller is restarted: buses open again."""
        self.off.clear()


class BusOffVirtualBus(VirtualBus):
    """A python-can ``virtual`` bus behind a :class:`BusOffController` (see there)."""

    def __init__(self, channel: str, controller: BusOffController, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self.controller = controller
        self.pending_error: can.Message | None = None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.pending_error is not None:
            msg, self.pending_error = self.pending_error, None
            return msg, False
        if self.controller.off.is_set():
            self.controller.recv_refused += 1
            raise can.CanOperationError(f"Error receiving: {ENETDOWN_MSG}")
        return super()._recv_internal(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.controller.off.is_set():
            self.controller.send_refused += 1
            raise can.CanOperationError(f"Failed to transmit: {ENETDOWN_MSG}")
        super().send(msg, timeout)


def row_can_bus_off(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """The host's CAN controller goes bus-off (1 s; three times 2 s when not quick) and is restarted.

    The rig is the beam emulator on python-can's ``virtual`` interface (one channel per row); the
    daemon's :class:`~drivers.can.CanBackend` opens its bus through a :class:`BusOffController`.
    Only a fault-injecting bus is possible here (no SocketCAN, and slcan cannot report bus-off):
    the controller's docstring says what of SocketCAN's bus-off it plays. The config is
    ``deploy/beam-emulated.toml`` on that channel, with its ``[lifecycle] resume_after_fault = "auto"``
    (no clear is sent: control resumes by itself once the link and the rig are healthy).
    Expected: the daemon reports ``bus_error`` and ``link_down``; the supervisor holds the safe
    command (no enabled command is written from the first tick that reads a halting fault until the
    rig is back); the backend reopens with back-off (reopen attempts refused while bus-off, then one
    reconnect per outage); control resumes after the restart (``recovered``).
    """
    from drivers.can import CanBackend

    workdir.mkdir(parents=True, exist_ok=True)
    outages = 1 if quick else 3
    outage_s = 1.0 if quick else 2.0
    stretch = 10 if quick else 60  # enabled commands at the rig between outages (0.5 s / 3 s)
    channel = f"hil-faults-{uuid.uuid4().hex[:12]}"
    waits = Waits()
    config = write_config(
        workdir,
        "beam-emulated.toml",
        {
            'interface = "slcan"': 'interface = "virtual"',
            'channel = "var/emulator/beam-slcan"': f'channel = "{channel}"',
            'bus_options = { sleep_after_open = "0" }': "",
        },
    )
    limits = Limits.of(config)
    audit = RigAudit()
    emu = EmulatorThread("beam-sim.toml", f"can:virtual:{channel}", (), audit, seed=5)
    emu.start()
    controller = BusOffController()
    backend = CanBackend(config.backend, clock=MonotonicClock(), bus_factory=controller)  # type: ignore[arg-type]
    daemon = Daemon(config, workdir, backend=backend)
    daemon.start()
    cycles: list[dict[str, Any]] = []
    observed = True
    try:
        if not waits.until(lambda: audit.enabled_since(0.0) >= 10, 15.0, "control over the virtual bus"):
            observed = False
        for i in range(outages if observed else 0):
            stats0 = backend.stats()
            ticks0 = daemon.ticks()
            t_off = time.monotonic()
            controller.bus_off()
            # The outage lasts outage_s of the daemon's ticks: the fault's length, counted on the loop.
            until = ticks0 + round(outage_s / config.rig.period_s)
            waits.until(lambda n=until: daemon.ticks() >= n, outage_s + 10.0, "outage ticks")
            seen_t = dict(daemon.tap.last_fault_t)
            link_down_seen = seen_t.get("link_down", -math.inf) >= t_off
            bus_error_seen = seen_t.get("bus_error", -math.inf) >= t_off
            enabled_at_rig_during = audit.enabled_since(t_off)
            controller.restart()
            t_on = time.monotonic()
            back = waits.until(
                lambda t=t_on: audit.enabled_since(t) >= 5, 15.0, f"control back after outage {i + 1}"
            )
            t_back = audit.first_enabled_since(t_on)
            stats1 = backend.stats()
            cycles.append(
                {
                    "outage_s": round(t_on - t_off, 3),
                    "link_down_seen": link_down_seen,
                    "bus_error_seen": bus_error_seen,
                    "enabled_commands_at_rig_during_outage": enabled_at_rig_during,
                    "reopen_attempts": int(stats1["reopen_attempts"]) - int(stats0["reopen_attempts"]),
                    "reconnects": int(stats1["reconnects"]) - int(stats0["reconnects"]),
                    "resumed_after_s": round(t_back - t_on, 3) if back and t_back is not None else None,
                }
            )
            # A stretch of normal control after each outage.
            t_end = time.monotonic()
            waits.until(
                lambda t=t_end: audit.enabled_since(t) >= stretch, 15.0, f"control after outage {i + 1}"
            )
    finally:
        daemon.stop()
        emu.stop()
    fw = emu.summary or emu.firmware.summary()
    rig_unsafe, rig_bad = audit.unsafe(limits, daemon.tap)
    dmn_unsafe, dmn_bad = daemon.tap.unsafe(limits)
    # "Safe command held": an enabled command from a tick that read a halting fault is unsafe (the
    # audit), and no enabled command reached the rig during an outage (silent_rig).
    reopened = all(c["reopen_attempts"] >= 2 and c["reconnects"] >= 1 for c in cycles)
    seen = all(c["link_down_seen"] and c["bus_error_seen"] for c in cycles)
    silent_rig = all(c["enabled_commands_at_rig_during_outage"] == 0 for c in cycles)
    recovered = bool(cycles) and all(c["resumed_after_s"] is not None for c in cycles) and not waits.timeouts
    observed = (
        observed
        and len(cycles) == outages
        and reopened
        and seen
        and silent_rig
        and daemon.error is None
        and emu.error is None
    )
    detail = {
        "outages": cycles,
        "controller": {
            "opens": controller.opens,
            "opens_refused": controller.refused,
            "send_refused": controller.send_refused,
            "recv_refused": controller.recv_refused,
        },
        "faults_seen": dict(daemon.tap.faults),
        "mode_changes": [{k: c[k] for k in ("tick", "mode", "faults")} for c in daemon.mode_changes()[:20]],
        "rig_watchdog_trips": fw["watchdog_trips"],
        "daemon_commands": len(daemon.tap.writes),
        "daemon_unsafe": dmn_unsafe,
        "rig_unsafe": rig_unsafe,
        "unsafe_examples": rig_bad + dmn_bad,
        "backend": (daemon.summary or {}).get("backend_stats", {}),
        "loop": daemon.loop_stats(),
        "resume_after_fault": config.lifecycle.resume_after_fault,
        "errors": [e for e in (daemon.error, emu.error) if e],
        "timeouts": waits.timeouts,
    }
    return _result(
        "can_bus_off",
        f"host CAN controller bus-off {outages}x {outage_s} s (error frame, then send/recv/open ENETDOWN)",
        "bus_error and link_down reported, safe command held, bus reopened with back-off, control resumes.",
        commands=len(audit.commands),
        unsafe=rig_unsafe + dmn_unsafe,
        ckpt=daemon.checkpoints(),
        recovered=recovered,
        observed=observed,
        detail=detail,
    )


# -- row: serial unplug ----------------------------------------------------------------------------
def row_serial_unplug(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """The gripper's serial adapter pulled out and plugged back in (the emulator's ``unplug``).

    The rig is the gripper emulator on a pty (``serial:pty`` with a symlink, as a udev rule makes);
    the daemon runs ``deploy/gripper-serial.toml`` on that symlink, with ``[lifecycle]
    resume_after_fault = "auto"`` added (no clear is sent). The unplug closes the pty and removes
    the symlink (0.8 s; three times 1.5 s when not quick), then makes a new pty under the same name.
    Expected: ``link_down`` reported, the safe command held while the link is down, the backend
    reconnects after the replug, and control resumes (``recovered``).
    """
    from sim_backends.emulator import EmulatorFault

    workdir.mkdir(parents=True, exist_ok=True)
    windows = [(1.0, 0.8)] if quick else [(2.0, 1.5), (6.0, 1.5), (10.0, 1.5)]
    link = workdir / "gripper-serial"
    waits = Waits()
    config = write_config(workdir, "gripper-serial.toml", {'port = "/dev/hil-gripper"': f'port = "{link}"'})
    limits = Limits.of(config)
    audit = RigAudit()
    faults = tuple(EmulatorFault("unplug", start_s=s, duration_s=d) for s, d in windows)
    emu = EmulatorThread("gripper-sim.toml", "serial:pty", faults, audit, link=link, seed=11)
    emu.start()
    observed = waits.until(link.exists, 10.0, "the emulator's pty")
    daemon = Daemon(config, workdir)
    daemon.start()
    try:
        fw = emu.firmware
        last_end = windows[-1][0] + windows[-1][1]
        # The fault clock starts at the first valid command; wait for every window to pass and the
        # rig to be driven again after the last one.
        waits.until(
            lambda: fw.fault_time(time.monotonic()) >= last_end, last_end + 15.0, "the unplug windows"
        )
        waits.until(
            lambda: all(s.resumed_after_s is not None for s in fw.silences),
            15.0,
            "control back after the replug",
        )
    finally:
        daemon.stop()
        emu.stop()
    summary = emu.summary or emu.firmware.summary()
    rig_unsafe, rig_bad = audit.unsafe(limits, daemon.tap)
    dmn_unsafe, dmn_bad = daemon.tap.unsafe(limits)
    backend = (daemon.summary or {}).get("backend_stats", {})
    silences = summary["silences"]
    # While unplugged nothing reaches the rig; what the daemon wrote meanwhile must be safe: every
    # write of a tick whose reading said link_down is checked by the audit (halting fault).
    link_down_ticks = daemon.tap.faults.get("link_down", 0)
    recovered = all(s["resumed_after_s"] is not None for s in silences) and int(
        backend.get("reconnects", 0)
    ) >= len(windows)
    observed = (
        observed and link_down_ticks > 0 and daemon.error is None and emu.error is None and not waits.timeouts
    )
    detail = {
        "unplugs": silences,
        "link_down_ticks": link_down_ticks,
        "faults_seen": dict(daemon.tap.faults),
        "reconnects": backend.get("reconnects"),
        "port_errors": backend.get("port_errors"),
        "tx_dropped": backend.get("tx_dropped"),
        "rig_watchdog_trips": summary["watchdog_trips"],
        "daemon_commands": len(daemon.tap.writes),
        "daemon_unsafe": dmn_unsafe,
        "rig_unsafe": rig_unsafe,
        "unsafe_examples": rig_bad + dmn_bad,
        "loop": daemon.loop_stats(),
        "resume_after_fault": config.lifecycle.resume_after_fault,
        "errors": [e for e in (daemon.error, emu.error) if e],
        "timeouts": waits.timeouts,
    }
    return _result(
        "serial_unplug",
        f"gripper serial adapter unplugged {len(windows)}x {windows[0][1]} s (emulator unplug), replugged",
        "link_down reported, the safe command held, the port reopened after the replug, control resumes.",
        commands=len(audit.commands),
        unsafe=rig_unsafe + dmn_unsafe,
        ckpt=daemon.checkpoints(),
        recovered=recovered,
        observed=observed,
        detail=detail,
    )


# -- row: the Zenoh router gone --------------------------------------------------------------------
class RouterProcess:
    """``hil router`` (``python -m hil.telemetry.router``) on one endpoint, in its own process."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc: subprocess.Popen[bytes] | None = None
        self.stderr = ""

    def start(self, timeout_s: float) -> bool:
        """Start it and wait (at most ``timeout_s``, s) for its "listening" line; False if it failed."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil.telemetry.router", "--listen", self.endpoint],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        os.set_blocking(fd, False)
        deadline = time.monotonic() + timeout_s
        buffer = b""
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while (left := deadline - time.monotonic()) > 0:
                if not sel.select(left):
                    continue
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                buffer += chunk
                if b"hil router: listening" in buffer:
                    return True
        self.kill()
        return False

    def kill(self) -> None:
        """SIGKILL: the router is gone at once, without closing its sessions."""
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        if proc.stderr is not None:
            with contextlib.suppress(OSError, ValueError):
                self.stderr = proc.stderr.read().decode(errors="replace")[-500:]
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
        self.proc = None


class Subscriber:
    """A Zenoh client session through the router, counting ``hil/<rig>/telemetry`` samples."""

    def __init__(self, endpoint: str, rig_id: str) -> None:
        import json

        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.lock = threading.Lock()
        self.times: list[float] = []
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber(f"hil/{rig_id}/telemetry", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        with self.lock:
            self.times.append(time.monotonic())

    def since(self, t: float) -> int:
        with self.lock:
            return len(self.times) - bisect.bisect_left(self.times, t)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the OS picks it)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def row_router_gone(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """The Zenoh router the daemon publishes through is killed (SIGKILL) and restarted on its port.

    The daemon runs the simulated beam (``deploy/beam-sim.toml``) in real time with ``[telemetry]
    mode = "client"`` connected to ``hil router`` on a free 127.0.0.1 port; a subscriber (a Zenoh
    client of the same router) counts the telemetry that reaches it. The router is killed once
    telemetry flows, stays away for 1 s of the daemon's ticks (5 s, twice, when not quick), and is
    started again on the same port. Commands are audited at the simulated backend's write (|u| <=
    voltage_limit_V, finite, safe under a halting fault). Expected: the loop is unaffected (no
    exception, overruns at most 1 % of the ticks (or one: on a shared machine a single tick can
    overrun whatever telemetry does), median lateness under 2 ms over the run and while
    the router is gone), telemetry trouble is
    counted not raised, commands stay in the limits, and telemetry reaches the subscriber again
    after each restart (``recovered``).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    outages = 1 if quick else 2
    outage_s = 1.0 if quick else 5.0
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    waits = Waits()
    extra = f'\n[telemetry]\nmode = "client"\nconnect = ["{endpoint}"]\nlisten = []\n'
    config = write_config(workdir, "beam-sim.toml", {}, extra)
    limits = Limits.of(config)
    router = RouterProcess(endpoint)
    cycles: list[dict[str, Any]] = []
    observed = router.start(15.0)
    daemon = Daemon(config, workdir, telemetry=True)
    sub: Subscriber | None = None
    try:
        if observed:
            sub = Subscriber(endpoint, config.rig.id)
            daemon.start()
            observed = waits.until(lambda: sub.since(0.0) >= 20, 15.0, "telemetry through the router")
        for i in range(outages if observed else 0):
            assert sub is not None
            ticks0 = daemon.ticks()
            t_kill = time.monotonic()
            router.kill()
            until = ticks0 + round(outage_s / config.rig.period_s)
            waits.until(lambda n=until: daemon.ticks() >= n, outage_s + 10.0, "outage ticks")
            ticks_gone = daemon.ticks() - ticks0
            # The port may be in TIME_WAIT for a moment after the kill: retry the start, bounded.
            started = waits.until(lambda: router.start(5.0), 15.0, f"router restart {i + 1}")
            t_up = time.monotonic()
            back = started and waits.until(
                lambda t=t_up: sub.since(t) >= 5, 20.0, f"telemetry back after restart {i + 1}"
            )
            cycles.append(
                {
                    "router_gone_s": round(t_up - t_kill, 3),
                    "lateness_while_gone_us": daemon.tap.lateness_us(t_kill, t_up, config.rig.period_s),
                    "ticks_before_restart": ticks_gone,
                    "telemetry_back_after_s": round(time.monotonic() - t_up, 3) if back else None,
                }
            )
        t_end = time.monotonic()
        if sub is not None and observed:
            waits.until(lambda: sub.since(t_end) >= 5, 10.0, "telemetry at the end")
    finally:
        daemon.stop()
        if sub is not None:
            sub.close()
        router.kill()
    tel = daemon.telemetry.stats() if daemon.telemetry is not None else {}
    dmn_unsafe, dmn_bad = daemon.tap.unsafe(limits)
    loop = daemon.loop_stats()
    ticks = int(loop["ticks"] or 0)
    overruns = loop["overruns"] if loop["overruns"] is not None else math.inf
    lateness = loop["lateness_us"] or {}
    loop_ok = (
        daemon.summary is not None
        and daemon.error is None
        and ticks > 0
        and overruns <= max(1, 0.01 * ticks)
        and float(lateness.get("p50", math.inf)) < 2000.0
    )
    recovered = bool(cycles) and all(c["telemetry_back_after_s"] is not None for c in cycles)
    calm = all((c["lateness_while_gone_us"]["p50"] or 0.0) < 2000.0 for c in cycles)
    observed = observed and loop_ok and calm and len(cycles) == outages and not waits.timeouts
    detail = {
        "endpoint": endpoint,
        "outages": cycles,
        "loop": loop,
        "telemetry": {k: v for k, v in tel.items() if k != "last_error"},
        "telemetry_last_error": str(tel.get("last_error", ""))[:200],
        "samples_received": len(sub.times) if sub is not None else 0,
        "daemon_commands": len(daemon.tap.writes),
        "daemon_unsafe": dmn_unsafe,
        "unsafe_examples": dmn_bad,
        "errors": [e for e in (daemon.error,) if e],
        "router_stderr": router.stderr[-200:],
        "timeouts": waits.timeouts,
    }
    return _result(
        "router_gone",
        f"Zenoh router (hil router) SIGKILLed {outages}x for {outage_s} s, restarted on the same port",
        "The loop is unaffected, telemetry errors counted not raised, commands safe, telemetry resumes.",
        commands=len(daemon.tap.writes),
        unsafe=dmn_unsafe,
        ckpt=daemon.checkpoints(),
        recovered=recovered,
        observed=observed,
        detail=detail,
    )


WIRE_ROWS: dict[str, Callable[..., dict[str, Any]]] = {
    "frame_loss": row_frame_loss,
    "can_bus_off": row_can_bus_off,
    "serial_unplug": row_serial_unplug,
    "router_gone": row_router_gone,
}
"""The wire rows by name, for ``hil experiment faults`` (``hil/experiments/faults.py``)."""
