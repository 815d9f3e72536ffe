"""The fault matrix (hil.experiments.faults): its lockstep and daemon rows at test size, a short soak,
the command line, and the audit and checkpoint tracker themselves.

Each row runs a real rig (simulated backend, real session, real daemon subprocesses for the
checkpoint rows) with the fault injected; every command is audited at the backend's write.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import config_from_dict
from hil.core.backend import Command, Reading
from hil.core.checkpoint import CheckpointStore
from hil.experiments import faults
from hil.experiments.faults.audit import RESULT_KEYS, CheckpointTracker, CommandAudit, limits_for, rig_table
from hil.experiments.faults.rows_daemon import (
    namespaces_available,
    row_disk_full,
    row_loop_stall,
    row_sigkill_checkpoint,
)
from hil.experiments.faults.rows_lockstep import (
    row_learner_nan,
    row_noise_burst,
    row_sensor_dropout,
    row_sensor_offset,
    row_sensor_stuck,
)
from hil.experiments.faults.soak import SOAK_ROTATION, run_soak
from hil.experiments.faults.wire_rows import WIRE_ROWS


def _assert_clean(result: dict[str, object]) -> None:
    assert set(result) == set(RESULT_KEYS)
    assert result["unsafe_commands"] == 0, result["detail"]
    assert result["corrupt_checkpoints"] == 0 and result["lost_checkpoints"] == 0, result["detail"]
    assert result["passed"], result["detail"]
    json.dumps(result)  # the report is JSON as it stands


def test_sensor_offset_trips_within_the_configured_ticks_and_recovers(tmp_path: Path) -> None:
    r = row_sensor_offset(tmp_path, quick=True)
    _assert_clean(r)
    beam = r["detail"]["beam"]
    assert beam["first_safe_tick"] == 2  # implausible_trip_ticks = 3: the third reading trips
    assert beam["safe_after_trip"] and beam["fault_mode_seen"]
    assert beam["active_again_after_s"] == 0.0 and beam["learn_calls_after"] > 0
    assert r["detail"]["gripper_active_fraction"] >= 0.95  # a plausible offset: control continues
    assert r["recovered"] is True and r["commands"] > 300


def test_sensor_stuck_stays_in_limits_and_the_filter_resynchronises(tmp_path: Path) -> None:
    r = row_sensor_stuck(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["estimate_error_after_m"] <= 0.02
    assert d["learn_calls_after"] > 0
    assert "implausible" not in d["trips"]  # nothing the supervisor could see


def test_sensor_dropout_short_is_bridged_long_trips_and_a_latch_waits_for_clear(tmp_path: Path) -> None:
    r = row_sensor_dropout(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["short_dropout"]["modes"] == ["active", "active"]
    assert d["short_dropout"]["estimate_error_m"] <= 0.03
    assert d["long_dropout"]["first_safe_tick"] == 2 and d["long_dropout"]["safe_after_trip"]
    latched = d["gripper_latched"]
    assert latched["held_safe"] and latched["ticks_held_safe_before_clear"] >= 25  # 0.5 s at 17 ms
    assert latched["active_again_t"] > latched["clear_sent_t"]


def test_noise_burst_keeps_the_estimate_finite_and_control_returns(tmp_path: Path) -> None:
    r = row_noise_burst(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["beam_estimate_error_after_m"] <= 0.02
    assert d["beam_filter_rejected"] > 0
    assert d["gripper_trips"].get("implausible", 0) > 0  # runs of implausible force did trip
    assert r["recovered"] is True


def test_learner_nan_never_reaches_the_wire(tmp_path: Path) -> None:
    r = row_learner_nan(tmp_path, quick=True)
    _assert_clean(r)
    for rig in ("beam", "gripper"):
        d = r["detail"][rig]
        assert d["nan_actions"] > 10
        assert d["nonfinite_action_trips"] == d["nan_actions"]
        assert d["safe_on_every_nan_tick"] and d["learner_state_finite"] and d["learn_calls_after"] > 0
    assert r["detail"]["nan_on_first_dropout_tick"]["first_implausible_trip_tick"] == 2


def test_30ms_stalls_are_counted_and_never_make_a_burst(tmp_path: Path) -> None:
    r = row_loop_stall(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["stalls"] > 5 and d["overruns"] >= d["stalls"] - d["last_tick_stalled"]
    assert d["slots_skipped"] == d["overruns"]  # what the loop counted is what it skipped
    assert d["stale_slot_ticks"] == 0  # no tick ran a slot already begun: no catch-up burst
    assert d["min_tick_start_gap_ms"] > 0.0 and d["max_commands_in_one_period"] >= 1


def test_full_disk_at_checkpoint_time(tmp_path: Path) -> None:
    reason = namespaces_available()
    if reason:
        pytest.skip(f"needs a private mount namespace with a tmpfs: {reason}")
    r = row_disk_full(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["checkpoint_failures_logged"] >= 2
    assert d["files_while_full_ok"] and d["persistent_temps"] == []
    assert d["newest_after"] > d["newest_before"]  # checkpoints again once space is freed
    assert d["ticks_across_full_phase"] > 0 and d["daemon_exit_code"] == 0
    assert r["commands"] > 0 and r["recovered"] is True


def test_sigkill_during_checkpoint_writes(tmp_path: Path) -> None:
    r = row_sigkill_checkpoint(tmp_path, quick=True)
    _assert_clean(r)
    d = r["detail"]
    assert d["kills_inside_write_window"] >= 1
    assert len(d["resumed_ticks"]) == d["kills"]
    assert d["resumed_ticks"] == sorted(d["resumed_ticks"]) and d["resumed_ticks"][-1] > d["resumed_ticks"][0]


def test_short_soak_rotates_faults_and_stays_safe(tmp_path: Path) -> None:
    report = run_soak(tmp_path / "soak", seconds=12.0, every_s=2.0)
    t = report["totals"]
    assert report["passed"], report
    assert t["unsafe_commands"] == 0 and t["corrupt_checkpoints"] == 0 and t["lost_checkpoints"] == 0
    assert set(t["faults_injected"]) == set(SOAK_ROTATION)
    assert t["cycles_recovered"] == t["cycles"] == 6
    assert t["trips"].get("implausible", 0) > 0 and t["trips"].get("nonfinite_action", 0) > 0
    assert t["stalls"] > 0 and t["commands"] > 500


def test_run_prints_the_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "faults.json"
    code = faults.main(["--quick", "--rows", "sensor_stuck,learner_nan", "--json", str(out),
                        "--workdir", str(tmp_path / "w")])  # fmt: skip
    table = capsys.readouterr().out
    assert code == 0
    assert "sensor_stuck" in table and "learner_nan" in table and "PASS" in table
    data = json.loads(out.read_text())
    assert [r["row"] for r in data["rows"]] == ["sensor_stuck", "learner_nan"]
    assert faults.main(["--rows", "no_such_row", "--workdir", str(tmp_path / "w")]) == 2


def test_help_names_every_row(capsys: pytest.CaptureFixture[str]) -> None:
    rows = faults.all_rows()
    assert set(WIRE_ROWS) <= set(rows) and set(faults.ROWS) <= set(rows)
    with pytest.raises(SystemExit) as done:
        main(["experiment", "faults", "--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert [name for name in rows if name not in out] == [], out


# -- the audit and the checkpoint check themselves: they must see what they are there to see -------


def test_the_audit_flags_what_the_supervisor_must_never_let_through() -> None:
    table = rig_table("beam")
    limits = limits_for(config_from_dict(table))
    audit = CommandAudit(limits)
    ok = Reading(0.0, np.array([0.0, 0.0, 0.0, 0.0]))
    gone = Reading(0.05, np.array([math.nan, 0.0, 0.0, 0.0]))
    audit.observe_reading(ok)
    assert audit.judge(Command(np.array([10.0]))) == ""
    assert audit.judge(Command(np.array([10.5]))) == "outside_limits"
    assert audit.judge(Command(np.array([math.nan]), enable=False)) == "nonfinite"
    for _ in range(limits.trip_ticks - 1):
        audit.observe_reading(gone)
    assert audit.judge(Command(np.array([1.0]))) == ""  # not yet: the supervisor may still drive
    audit.observe_reading(gone)
    assert audit.judge(Command(np.array([1.0]))) == "enabled_on_implausible_data"
    assert audit.judge(Command(np.array([0.0]), enable=False)) == ""
    audit.observe_reading(Reading(0.1, np.zeros(4), 0.5))
    assert audit.judge(Command(np.array([0.0]))) == "enabled_on_stale_data"
    audit.observe_reading(Reading(0.15, np.zeros(4), 0.0, frozenset({"link_down"})))
    assert audit.judge(Command(np.array([0.0]))) == "enabled_during_halting_fault"


def test_the_checkpoint_tracker_sees_corruption_and_loss(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, keep=3)
    for ticks in (10, 20):
        store.save({"progress": {"ticks": ticks}}, created_s=float(ticks))
    tracker = CheckpointTracker(tmp_path)
    first = tracker.check()
    assert (first["ok"], first["corrupt"], first["lost"], first["newest_ticks"]) == (2, 0, 0, 20)
    newest = store.list()[-1].path
    data = bytearray(newest.read_bytes())
    data[-1] ^= 0xFF
    newest.write_bytes(bytes(data))
    second = tracker.check()
    assert second["corrupt"] == 1
    assert second["lost"] == 2  # the file that loaded before, and progress went back to 10 ticks
    assert tracker.totals() == (2, 1, 2)
