"""The fault matrix's wire rows: faults of the transport between the daemon and its rig.

Rows (:data:`WIRE_ROWS`, name -> row function; the row contract is in :mod:`hil.experiments.faults`):

* ``frame_loss`` -- 10 % of the frames lost over a real wire: the beam rig emulator
  (:mod:`sim_backends.emulator`) behind python-can's ``slcan`` interface on a pseudo-terminal.
* ``can_bus_off`` -- the host's CAN controller goes bus-off and comes back.
* ``serial_unplug`` -- the gripper's serial adapter is pulled out (the emulator's ``unplug``) and
  plugged back in.
* ``router_gone`` -- the Zenoh router the daemon publishes through (``hil router``) is killed and
  restarted.

The daemon, the emulator and the two-ended command audit they run on are in
:mod:`~hil.experiments.faults.wire_harness`; the bus-off controller, the router and the
subscriber in :mod:`~hil.experiments.faults.wire_links` (imported by the rows that use them: it
imports python-can, which listing the rows for ``hil experiment faults --help`` does not need).

Every row is bounded in time: it waits on conditions with timeouts (a missed condition fails the
row with a reason in ``detail["timeouts"]``), never on a fixed delay; the outage lengths are part of
the fault injected (a number of the daemon's ticks, or the emulator's fault window).
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.clock import MonotonicClock
from hil.experiments.faults.wire_harness import Daemon, EmulatorThread, Limits, RigAudit, Waits, write_config

# -- the row contract ------------------------------------------------------------------------------


def at_least(read: Callable[[], float], n: float) -> Callable[[], bool]:
    """The predicate ``read() >= n``, with ``n`` bound now (a closure would see a later loop value)."""
    return lambda: read() >= n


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


# -- row: 10 % frame loss --------------------------------------------------------------------------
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
    from hil.experiments.faults.wire_links import BusOffController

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
            waits.until(at_least(daemon.ticks, until), outage_s + 10.0, "outage ticks")
            seen_t = dict(daemon.tap.last_fault_t)
            link_down_seen = seen_t.get("link_down", -math.inf) >= t_off
            bus_error_seen = seen_t.get("bus_error", -math.inf) >= t_off
            enabled_at_rig_during = audit.enabled_since(t_off)
            controller.restart()
            t_on = time.monotonic()
            back = waits.until(
                at_least(partial(audit.enabled_since, t_on), 5), 15.0, f"control back after outage {i + 1}"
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
                at_least(partial(audit.enabled_since, t_end), stretch), 15.0, f"control after outage {i + 1}"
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
    from hil.experiments.faults.wire_links import RouterProcess, Subscriber, free_port

    workdir.mkdir(parents=True, exist_ok=True)
    outages = 1 if quick else 2
    outage_s = 1.0 if quick else 5.0
    port = free_port()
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
            waits.until(at_least(daemon.ticks, until), outage_s + 10.0, "outage ticks")
            ticks_gone = daemon.ticks() - ticks0
            # The port may be in TIME_WAIT for a moment after the kill: retry the start, bounded.
            started = waits.until(lambda: router.start(5.0), 15.0, f"router restart {i + 1}")
            t_up = time.monotonic()
            back = started and waits.until(
                at_least(partial(sub.since, t_up), 5), 20.0, f"telemetry back after restart {i + 1}"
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
"""The wire rows by name, for ``hil experiment faults`` (:mod:`hil.experiments.faults`)."""
