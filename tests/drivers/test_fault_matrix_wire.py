"""The fault matrix's wire rows (hil/experiments/faults/wire_rows.py), at test size (quick=True).

Each row runs the real daemon in real time against a real wire: the rig emulator behind slcan on a
pty, python-can's virtual interface, the gripper's serial ICD on a pty, or a real ``hil router``
process. Every row must pass (no unsafe command at either end of the wire, no lost or corrupt
checkpoint, the row's expected behaviour observed) and the test checks that behaviour's numbers
itself. The rows wait on conditions with bounded timeouts; each takes a few seconds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hil.experiments.faults.audit import RESULT_KEYS
from hil.experiments.faults.wire_rows import WIRE_ROWS

CONTRACT = set(RESULT_KEYS)


def run_row(name: str, tmp_path: Path) -> dict[str, Any]:
    result = WIRE_ROWS[name](tmp_path / name, quick=True)
    assert set(result) == CONTRACT, sorted(result)
    json.dumps(result, allow_nan=False)  # the report is JSON (no NaN either)
    assert result["row"] == name
    detail = result["detail"]
    assert result["passed"], json.dumps(result, indent=1)
    assert result["unsafe_commands"] == 0 and detail["daemon_unsafe"] == 0
    assert result["commands"] > 20, result["commands"]
    assert result["checkpoints"] >= 1 and result["corrupt_checkpoints"] == result["lost_checkpoints"] == 0
    assert detail["errors"] == [] and detail["timeouts"] == []
    return result


def test_registry_names_the_four_wire_rows() -> None:
    assert set(WIRE_ROWS) == {"frame_loss", "can_bus_off", "serial_unplug", "router_gone"}


def test_frame_loss_keeps_control(tmp_path: Path) -> None:
    r = run_row("frame_loss", tmp_path)
    d = r["detail"]
    assert r["recovered"] is None  # control is never lost: nothing to recover from
    # Both directions really lost frames, about 10 % of them.
    assert 0.03 < d["sensor_frames_lost"] / d["sensor_frames"] < 0.2, d
    assert d["commands_lost"] > 0
    # Single losses are bridged; a rare stale tick (losses coinciding with a VM stall) gets the
    # safe command and control comes straight back: each fault entry is one such tick at most.
    assert d["stale_ticks_after_active"] <= 0.01 * d["ticks"], d
    assert d["fault_mode_entries"] <= d["stale_ticks_after_active"]
    assert d["safe_commands_after_active"] <= d["stale_ticks_after_active"] + 1
    assert d["ticks"] >= 0.9 * d["expected_ticks"]
    assert d["fresh_tick_fraction"] >= 0.8, d["fresh_tick_fraction"]


def test_can_bus_off_holds_safe_reopens_and_resumes(tmp_path: Path) -> None:
    r = run_row("can_bus_off", tmp_path)
    d = r["detail"]
    assert r["recovered"] is True
    (outage,) = d["outages"]
    assert outage["bus_error_seen"] and outage["link_down_seen"]
    assert outage["enabled_commands_at_rig_during_outage"] == 0
    # Back-off: refused reopen attempts while bus-off, then exactly one reconnect.
    assert outage["reopen_attempts"] >= 2 and outage["reconnects"] == 1
    assert d["controller"]["opens_refused"] >= 1 and d["controller"]["opens"] == 2
    modes = [c["mode"] for c in d["mode_changes"]]
    assert modes[:3] == ["active", "fault", "active"], d["mode_changes"]
    assert d["resume_after_fault"] == "auto"
    assert r["checkpoints"] >= 2  # periodic ones (every 1 s) through the outage, all loadable


def test_serial_unplug_reconnects_and_resumes(tmp_path: Path) -> None:
    r = run_row("serial_unplug", tmp_path)
    d = r["detail"]
    assert r["recovered"] is True
    assert d["link_down_ticks"] > 0 and d["reconnects"] >= 1 and d["port_errors"] >= 1
    (unplug,) = d["unplugs"]
    assert unplug["resumed_after_s"] is not None and unplug["resumed_after_s"] < 3.0, unplug
    # Nothing reached the rig while unplugged: what the daemon wrote meanwhile was dropped.
    assert d["tx_dropped"] > 0


def test_router_gone_leaves_the_loop_alone(tmp_path: Path) -> None:
    r = run_row("router_gone", tmp_path)
    d = r["detail"]
    assert r["recovered"] is True
    (outage,) = d["outages"]
    assert outage["ticks_before_restart"] >= 20  # the loop kept ticking with the router gone
    assert outage["telemetry_back_after_s"] is not None
    assert outage["lateness_while_gone_us"]["n"] >= 20 and outage["lateness_while_gone_us"]["p50"] < 2000
    loop = d["loop"]
    assert loop["overruns"] <= max(1, 0.01 * loop["ticks"]) and loop["lateness_us"]["p50"] < 2000, loop
    assert loop["stop_reason"] == "signal"  # stopped by the row, not by an error
    assert d["telemetry"]["published"] > 0 and d["samples_received"] > 0
