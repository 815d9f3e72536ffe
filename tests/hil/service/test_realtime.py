"""hil.service.realtime: sleep-then-spin, thread-level SCHED_FIFO/affinity, mlockall, GC in the slack."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path

import pytest

from hil.config import RealtimeConfig
from hil.core.clock import VirtualClock
from hil.core.loop import FixedRateLoop
from hil.service.realtime import GC_FORCE_FACTOR, SlackCollector, SpinClock, apply_realtime

ROOT = Path(__file__).resolve().parents[3]


def test_spin_clock_never_wakes_early_and_spins_the_last_stretch() -> None:
    clock = SpinClock(0.002)
    early = []
    for _ in range(20):
        deadline = time.monotonic() + 0.003
        clock.sleep_until(deadline)
        early.append(deadline - time.monotonic())
    assert max(early) <= 0.0  # never returns before the deadline
    clock.sleep_until(time.monotonic() - 1.0)  # a deadline in the past returns at once
    with pytest.raises(ValueError):
        SpinClock(-1e-6)


def _in_thread(fn):  # type: ignore[no-untyped-def]
    """Run ``fn`` in a fresh thread (the policies are per thread: never change pytest's own)."""
    out: dict[str, object] = {}

    def body() -> None:
        out["result"] = fn()

    t = threading.Thread(target=body)
    t.start()
    t.join(timeout=10)
    assert not t.is_alive()
    return out["result"]


def test_fifo_and_affinity_apply_to_the_calling_thread_only() -> None:
    cpu = min(os.sched_getaffinity(0))
    main_policy = os.sched_getscheduler(0)
    main_cpus = os.sched_getaffinity(0)

    def apply() -> tuple[object, int, set[int]]:
        report = apply_realtime(RealtimeConfig(sched_fifo_priority=5, cpu_affinity=(cpu,), gil_switch_us=0))
        return report, os.sched_getscheduler(0), os.sched_getaffinity(0)

    report, policy, cpus = _in_thread(apply)
    if report.warnings:  # an unprivileged CI: the refusal is one line naming what to grant
        assert any("SCHED_FIFO 5 not set" in w and "CAP_SYS_NICE" in w for w in report.warnings)
        assert report.sched_fifo_priority == 0 and not report.realtime_policy
    else:
        assert policy == os.SCHED_FIFO and report.sched_fifo_priority == 5 and report.realtime_policy
    assert cpus == {cpu} and report.cpu_affinity == (cpu,)
    # pytest's thread is untouched
    assert os.sched_getscheduler(0) == main_policy and os.sched_getaffinity(0) == main_cpus


def test_a_cpu_that_does_not_exist_is_one_warning_not_an_error() -> None:
    report = _in_thread(lambda: apply_realtime(RealtimeConfig(cpu_affinity=(4095,), gil_switch_us=0)))
    assert report.cpu_affinity == ()
    assert len(report.warnings) == 1 and "CPU affinity [4095] not set" in report.warnings[0]


def test_gil_switch_interval_is_lowered() -> None:
    before = sys.getswitchinterval()
    try:
        report = apply_realtime(RealtimeConfig(gil_switch_us=250.0))
        assert sys.getswitchinterval() == pytest.approx(250e-6)
        assert report.gil_switch_us == 250.0
    finally:
        sys.setswitchinterval(before)


def test_mlockall_locks_memory_in_a_child_process() -> None:
    code = (
        "import json; from hil.config import RealtimeConfig\n"
        "from hil.service.realtime import apply_realtime\n"
        "r = apply_realtime(RealtimeConfig(mlockall=True, gil_switch_us=0))\n"
        "lck = [l for l in open('/proc/self/status') if l.startswith('VmLck')][0].split()[1]\n"
        "print(json.dumps({'locked': r.mlockall, 'warnings': r.warnings, 'vmlck_kb': int(lck)}))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    if out["locked"]:
        assert out["vmlck_kb"] > 1000 and not out["warnings"]
    else:
        assert len(out["warnings"]) == 1 and out["warnings"][0].startswith("mlockall not done")


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_slack_collector_collects_only_with_slack_and_restores_gc() -> None:
    was_enabled = gc.isenabled()
    now = [0.0]
    collector = SlackCollector(0.003, lambda: now[0])
    try:
        assert not gc.isenabled() and collector.frozen > 0 and gc.get_freeze_count() > 0
        threshold = gc.get_threshold()[0]
        cycle = _Cycle()
        alive = weakref.ref(cycle)
        del cycle
        for _ in range(threshold + 10):
            _Cycle()
        assert alive() is not None  # automatic collection is off: the cycle is still there
        collector(0.001)  # only 1 ms of slack: deferred
        assert collector.deferred == 1 and collector.collections == [0, 0, 0] and alive() is not None
        collector(0.010)  # 10 ms of slack: generation 0 collected
        assert collector.collections[0] == 1 and alive() is None
        assert collector.duration.count == 1
        # Without any slack for long, it collects anyway once generation 0 is far past its threshold.
        for _ in range(GC_FORCE_FACTOR * threshold + 10):
            _Cycle()
        collector(0.0)
        assert collector.forced == 1
        stats = collector.stats()
        assert set(stats) == {"frozen_objects", "collections", "deferred", "forced", "duration_us"}
    finally:
        collector.close()
        collector.close()  # idempotent
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


def test_loop_calls_on_slack_with_the_next_deadline_outside_the_compute_time() -> None:
    clock = VirtualClock()
    seen: list[tuple[float, float]] = []
    loop = FixedRateLoop(0.05, clock, on_slack=lambda nxt: seen.append((clock.now(), nxt)))
    loop.run(lambda k, deadline: k < 4)
    assert [round(n, 9) for _, n in seen] == [0.05, 0.10, 0.15, 0.20]
    assert all(nxt > now for now, nxt in seen)


def test_hil_run_reports_what_it_applied(tmp_path: Path) -> None:
    summary = tmp_path / "s.json"
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "deploy/gripper-sim.toml", "--duration", "0.5", "--quiet",
         "--no-api", "--no-telemetry", "--sched-fifo", "7", "--cpu", str(min(os.sched_getaffinity(0))),
         "--summary", str(summary)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rt = json.loads(summary.read_text())["realtime"]
    assert rt["cpu_affinity"] == [min(os.sched_getaffinity(0))]
    if rt["warnings"]:
        assert rt["sched_fifo_priority"] == 0 and rt["spin_us"] == 0.0  # no spinning without FIFO
        assert "warning: realtime: SCHED_FIFO 7 not set" in proc.stderr
    else:
        assert rt["sched_fifo_priority"] == 7 and rt["realtime_policy"] and rt["spin_us"] == 400.0
    assert rt["gc"]["frozen_objects"] > 0


def test_bad_sched_fifo_priority_is_a_config_error(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "deploy/gripper-sim.toml", "--sched-fifo", "120"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "realtime.sched_fifo_priority" in proc.stderr
