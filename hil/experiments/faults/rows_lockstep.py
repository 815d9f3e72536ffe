"""The fault matrix's lockstep rows: a simulated rig on virtual time, one sensor or learner fault
injected, every command audited (:class:`~hil.experiments.faults.audit.CommandAudit`).

Rows: ``sensor_offset``, ``sensor_stuck``, ``sensor_dropout``, ``noise_burst``, ``learner_nan``
(each ``row_<name>(workdir, *, quick) -> dict``, the row contract of :mod:`hil.experiments.faults`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import HilConfig
from hil.core.backend import Fault
from hil.core.clock import VirtualClock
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
    row_result,
)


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

    ckdir = fresh_dir(workdir / "ckpt")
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
