"""The real-time soak (``hil experiment faults --soak``): the simulated gripper in real time, the
next fault of :data:`SOAK_ROTATION` every ``every_s`` seconds, every command audited and every
checkpoint checked after each cycle.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, TextIO

from hil.common.jsonsafe import jsonable
from hil.core.backend import Fault
from hil.core.clock import MonotonicClock
from hil.experiments.faults.audit import (
    AuditedBackend,
    CheckpointTracker,
    CommandAudit,
    LearnerProbe,
    build_config,
    fresh_dir,
    limits_for,
    merged,
    rig_table,
    wait_until,
)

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
    workdir = fresh_dir(workdir)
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
    if not wait_until(lambda: session.mode == "active" or not thread.is_alive(), 10.0):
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
